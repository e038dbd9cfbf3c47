# yaml-language-server: $schema=../schema/contract.schema.json
# Cable insertion: the residual corrects end-effector translation (not the gripper), a
# different mask from the LEGO grasp, with an event gate on releasing the plug. The mask is the
# planar translation: the miss is planar (the test router's port sits off its case's centre),
# and with z in the mask the same budget learned less (57% against 74% of held-out attempts,
# README, "The sim: cable_insert").
name: cable_insert
task: cable_insert
subtask: insert
arm: right
description: >
  Insert the held connector into the destination port. The base policy unplugs the cable
  and carries the connector to the port; the residual corrects the right end effector's
  x and y by up to 1 cm to align it over the socket.

entry:
  # the connector is in the gripper, the port is in view and within a centimetre
  when: >
    plug.held and wrist.port_visible and not plug.seated
    and abs(plug.offset_x) <= 1 cm and abs(plug.offset_y) <= 1 cm
  frames: 5

action:
  mask: [right.x, right.y]
  bounds: {right.x: 0.01, right.y: 0.01}   # metres
  clip: {right.x: [-0.3, 0.3], right.y: [-0.25, 0.25]}   # over the table
  smoothing: 0.5

success:
  gates:
    - gripper.opening >= 0.8         # the gripper let go of the connector after insertion
  postcondition: plug.seated and not plug.held and plug.depth >= 5 mm
  hold_s: 0.5
  # the plug let go outside the socket (on the collar, or dropped), or the robot pushes too hard;
  # one let go inside the mouth may still drop home, and the hold or the budget decides it
  failure: (not plug.held and plug.depth < 2 mm) or abs(wrench.fz) >= 25 N
  # partly in but not latched: a person decides
  uncertain: plug.depth >= 2 mm and not plug.seated

budget:
  max_steps: 240                     # 8 s at 30 Hz

reset:
  after_success: []                  # a seated plug cannot be undone in place: restage
  after_failure:
    - primitive: move_ee_to          # back off 2 cm above where the attempt began
      args: {x: at_entry(ee.x), y: at_entry(ee.y), z: at_entry(ee.z) + 2 cm}
      max_steps: 90
  retry_in_place: true
  max_retries: 2
  budget_steps: 240
  fallback: human                    # an operator puts the connector back in the gripper

evaluation:
  handoff: base

labels: review                       # a person reviews the verifier's labels

# Learner: as for the LEGO grasp, one exploration draw held over the attempt (the correction that
# seats the connector is one offset for the whole descent, and it is what the critic can then
# tell apart), the critic's value weighted 10 against BC, and BC only toward the successes the
# critic values above the actor's own residual (held-out local success over seeds 0-5: 71.3%
# against 62.0% without, and no seed under 65%; docs/learner-experiments.md).
learner:
  exploration_noise: 0.2
  reference_dropout: 0.3
  exploration_correlation_s: 10.0
  lambda_q: 10.0
  bc_q_filter: true
