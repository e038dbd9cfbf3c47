"""The robot server's protocol: the backend protocol as request/reply frames.

    client                                   robot server
      | -- {"auth": TOKEN, "role": "control"} --> |   first frame, within AUTH_TIMEOUT_S
      | <-- hello: {"protocol", "task", "robot", "safety"} |   the TaskSpec catalogue + coordinates
      | -- {"call": "step", "args": {"action": (A,)}} --> |
      | <-- {"paused": true, "call": "step"} ----------- |   only while the operator pauses:
      | <-- {"value": {...}, "paused_s": 12.5} ----------- |   the reply follows the resume
      | <-- {"value": {...}} ---------------------------- |   one reply per request
      | <-- text frame "bad_request: ..." --------------- |   an error; the link stays open
      ...                                                |   (auth, busy: the server then closes)

Frames are binary msgpack-numpy (`parts_cli.serve.wire`); a text frame is always an error,
its first word the kind (`auth`, `busy`, `bad_request`, `backend`, or `human`: a label or
scene restore no human at the robot could give, e.g. `human: no human at the terminal:
standard input closed`; the link stays up). A request that would
move the robot (MOVES) while the operator's pause is on (`p` + Enter at the server) is held
until the resume: the server first sends a `paused` frame, after which the client waits
without a reply timeout (the pings still watch the link); the reply then carries `paused_s`,
and the robot time that passed meanwhile is left out of `robot_time` (never charged to the
rollout budget). After the operator's stop (`s` + Enter) every reply to that client carries
`"stop": true`: its run stops at the next safe point, as after a first Ctrl-C. Both sides send
websocket pings every PING_INTERVAL_S and drop a peer that misses PING_TIMEOUT_S, so a
frozen peer is dropped within about 4 s (the ping interval, the pong timeout, then the
closing handshake's 1 s), a killed one at once; the robot then holds still.
"""

from __future__ import annotations

PROTOCOL = 2  # 2: the operator's pause (`paused` frames, `paused_s`) and stop (`stop`)
PING_INTERVAL_S = 1.0
PING_TIMEOUT_S = 2.0
AUTH_TIMEOUT_S = 5.0
WATCH_POLL_S = 0.05  # while a primitive runs, how often the link is looked at for an e-stop
MAX_REQUEST_BYTES = 1 << 20  # requests are small: an action, a primitive's parameters, evidence
MAX_REPLY_BYTES = 64 << 20  # replies may carry camera images

# method -> (argument names and the Python types they must have)
METHODS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "reset": {"seed": int},
    "observe": {},
    "step": {},  # "action": an (A,) array, checked by the server
    "primitive": {"name": str, "arm": str, "max_steps": int, "params": dict},
    "restage": {"subtask": str, "seed": int},
    "robot_time": {},
    "ground_truth": {"subtask": str, "arm": str},
    "task_report": {},
    "human_label": {"subtask": str, "evidence": dict},
    "human_restore": {"subtask": str, "reason": str},
    "estop": {"engaged": bool},
}
MOVES = ("reset", "step", "primitive", "restage", "human_restore")  # held while paused
