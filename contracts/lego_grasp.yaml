# yaml-language-server: $schema=../schema/contract.schema.json
# The paper's right-arm LEGO grasp (appendix "Human Contracts and Executable Scaffolding").
name: lego_grasp
task: lego_sort
subtask: grasp
arm: right
description: >
  Grasp a small brick from the table. The base policy approaches, lifts, transports
  and places; the residual corrects right-gripper openness only.

entry:
  # gripper open, in the tabletop grasp band, a brick centred in the wrist view, not in a bin
  when: >
    gripper.opening >= 0.8 and ee.height <= 6 cm and ee.height >= 0.5 cm
    and wrist.brick_centered and brick.distance <= 2 cm and not brick.in_bin
  frames: 3

action:
  mask: [right.gripper]
  bounds: {right.gripper: 0.5}
  clip: {right.gripper: [0.0, 1.0]}
  smoothing: 0.0

success:
  gates:
    - gripper.opening <= 0.6        # the gripper closed at some point of the attempt
  postcondition: ee.z - at_entry(ee.z) >= 5 cm and brick.lift_height >= 3 cm and wrist.brick_held
  hold_s: 1.0
  evidence:
    signals: [wrist.brick_held]
    max_age_s: 0.25
  failure: gripper.opening <= 0.02   # closed on nothing

budget:
  max_s: 6.0

reset:
  after_success:
    - primitive: lower_until_contact
      args: {z: at_entry(ee.z)}
      max_steps: 90
    - primitive: open
      max_steps: 30
    - primitive: move_ee_to
      args: {x: ee.x, y: ee.y, z: at_entry(ee.z)}
      max_steps: 60
  after_failure:
    - primitive: open
      max_steps: 30
  retry_in_place: true
  max_retries: 3
  budget_steps: 300
  fallback: restage

evaluation:
  handoff: base

labels: auto

compose:
  recurs: true
