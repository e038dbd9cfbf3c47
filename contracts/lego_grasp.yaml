# yaml-language-server: $schema=../schema/contract.schema.json
# The right-arm LEGO grasp, revised from the paper's contract (the appendix's "Human
# Contracts and Executable Scaffolding", field for field in
# examples/contracts/lego_grasp_paper.yaml) after the program review (`parts dry-run
# --exploration`) and the learner's measurements on this sim:
#   - entry: the moment the base starts closing on a brick centred between the fingers (the
#     paper's entry, the gripper still open, leaves the residual to learn *when* to close,
#     and exploration noise drawn before the fingers straddle the brick closes them early);
#   - motion budget 8 s (6 s ended attempts with the brick held before the 1 s hold was over);
#   - learner: exploration drawn once per attempt, lambda_Q 10 (a closure that is the same
#     over the attempt is what succeeds here, and it is what the critic can then tell apart),
#     and BC only toward the successes the critic values above the actor's own residual (a
#     weak closure that happened to hold a large brick no longer holds the actor back).
# Mask, bounds, clip, success, reset and evaluation are the paper's.
name: lego_grasp
task: lego_sort
subtask: grasp
arm: right
description: >
  Grasp a small brick from the table. The frozen base policy approaches, lifts, transports
  and places; the residual corrects right-gripper openness only.

# Entry states: the base has begun to close the gripper (commanded openness at most 0.75)
# in the tabletop grasp band, and the right wrist view confirms a brick near the gripper
# centre (within 1 cm), outside the sorting bins; several consecutive qualifying
# observations before the residual is switched in.
entry:
  when: >
    gripper.command <= 0.75 and ee.height <= 6 cm and ee.height >= 0.5 cm
    and wrist.brick_centered and brick.distance <= 1 cm and not brick.in_bin
  frames: 3

# Correctable actions: M = right gripper openness only (the other coordinates follow the
# base), residual bounded by +/- 0.5, final openness clipped to [0, 1].
action:
  mask: [right.gripper]
  bounds: {right.gripper: 0.5}
  clip: {right.gripper: [0.0, 1.0]}
  smoothing: 0.0

# Success: the brick lifted at least 5 cm above the attempt's recorded grasp height
# (at_entry), both the physical lift and fresh wrist-image evidence of holding, for 1.0 s.
success:
  gates:
    - gripper.opening <= 0.6        # the gripper closed at some point of the attempt
  postcondition: ee.z - at_entry(ee.z) >= 5 cm and brick.lift_height >= 3 cm and wrist.brick_held
  hold_s: 1.0
  evidence:
    signals: [wrist.brick_held]
    max_age_s: 0.25
  failure: gripper.opening <= 0.02   # closed on nothing

# Termination: the attempt ends on its outcome or after its motion budget.
budget:
  max_s: 8.0

# Reset goal (training only): lower the held brick at its current planar position until it
# touches the table (at most down to 0.4 cm, the grasp height), release and reopen, rise back to
# the attempt's entry height; after an empty or missed grasp, reopen and retry in place
# while the entry conditions still hold (reopened, the gripper no longer meets this entry,
# so the backend restages the next attempt). Resets have a finite budget and
# report failure (then the backend restages the subtask).
reset:
  after_success:
    - primitive: lower_until_contact
      args: {z: 0.4 cm}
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

# Full-task evaluation: after a verified grasp, return to the base policy for transport
# and placement; the training place-back reset does not run.
evaluation:
  handoff: base
  on_failure: base

labels: auto

# One grasp per brick: the bottleneck recurs at every new entry.
compose:
  recurs: true

# Learner (TD3+BC, paper Sec. III-B); the weights not named here are the defaults.
learner:
  lambda_q: 10.0                   # the critic's value against BC to successful residuals
  exploration_correlation_s: 10.0  # one exploration draw per attempt (attempts last <= 8 s)
  bc_q_filter: true                # clone a success's residual only where the critic prefers it
