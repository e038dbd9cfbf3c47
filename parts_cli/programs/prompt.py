"""The prompt a coding agent receives: contract, interfaces, catalogue, primitives, episodes."""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from pathlib import Path

from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.programs import interfaces

_TASK = """\
# Write the programs of contract `{name}` (task `{task}`, arm `{arm}`)

You write three Python programs that run beside a robot's control loop for one
bottleneck subtask: a selector (when does the residual take over), a verifier
(did the attempt succeed) and a reset program (prepare the next attempt with the
backend's motion primitives). They never command motors directly.

## What to write

Called as `CMD <prompt_file> <output_dir>` in a working folder that holds this
file, `contract.yaml`, `interfaces.py`, `catalogue.json` and
`generated/{{selector,verifier,reset}}.py`: WORKING programs made from the
contract. Start from them. Write any of these files into <output_dir>:

- `selector.py` with `class ContractSelector` (the `Selector` protocol, plus
  `entry_holds` is optional) returning `"{name}"` or None;
- `verifier.py` with `class ContractVerifier` (the `Verifier` protocol);
- `reset.py` with `class ContractReset` (the `ResetProgram` protocol).

Each class is constructed as `Cls(contract, spec)` (`parts_cli.contract.models.Contract`,
`parts_cli.catalogue.TaskSpec`) and its methods must take exactly the parameters
of the protocol. Compile predicates with
`parts_cli.contract.predicate.compile_expression(text, spec, arm, contract=..., field=...)`;
the result `expr` has `expr.signals`, `expr.snapshot(signals)` (values of its
`at_entry(...)` parts; take it when an attempt starts), `expr(signals, snapshot)`
and `expr.truth(signals, snapshot)`. Never `eval`/`exec` contract text.

Your files are accepted only if they parse, import in a subprocess, implement
the interfaces and pass a smoke test (synthetic observations built from the
catalogue; the reset program against a small fake backend; the verifier must
end an attempt by its motion budget). Otherwise the generated programs are kept.
Files you do not write stay as generated.
"""


def agent_prompt(
    contract: Contract, contract_text: str, spec: TaskSpec, episodes: Sequence[Path]
) -> str:
    """The whole prompt as Markdown."""
    parts = [
        _TASK.format(name=contract.name, task=contract.task, arm=contract.arm),
        "## The contract\n\n```yaml\n" + contract_text.rstrip() + "\n```\n",
        "## The interfaces (`parts_cli/programs/interfaces.py`)\n\n```python\n"
        + inspect.getsource(interfaces).rstrip()
        + "\n```\n",
        _catalogue(spec),
        _primitives(spec),
        _episodes(episodes),
    ]
    return "\n".join(parts)


def _catalogue(spec: TaskSpec) -> str:
    """Signals as observations carry them, and the action coordinates."""
    lines = [
        f"## Signal catalogue of `{spec.name}` (control at {spec.control_hz:g} Hz)\n",
        "`obs.signals[name]` is a float (bools 0.0/1.0); `obs.signal_times[name]` is the",
        "capture time of its evidence; `obs.time` is robot time. Per-arm signals are",
        f"published as `<arm>.<name>` for arms {', '.join(spec.arms)}; contracts may write the bare name.\n",
        "| name | unit | rate | meaning |",
        "|---|---|---|---|",
    ]
    for signal in spec.signals:
        name = f"<arm>.{signal.name}" if signal.per_arm else signal.name
        rate = f"{signal.rate_hz:g} Hz" if signal.rate_hz else "control"
        lines.append(f"| `{name}` | {signal.unit} | {rate} | {signal.description} |")
    lines += [
        "",
        "Action coordinates: "
        + ", ".join(f"`{c.name}` [{c.low:g}, {c.high:g}] {c.unit}" for c in spec.actions),
        "",
    ]
    return "\n".join(lines)


def _primitives(spec: TaskSpec) -> str:
    lines = [
        "## Motion primitives\n",
        "`backend.primitive(name, arm, max_steps, **params) -> MotionResult(ok, steps, message)`;",
        "it reports failure instead of raising. `backend.restage(subtask, seed)` restages the",
        "subtask; `backend.human.restore_scene(subtask, reason) -> bool` asks a person.\n",
    ]
    for primitive in spec.primitives:
        params = ", ".join(
            f"{p.name} [{p.unit}]{'' if p.required else ' (optional)'}" for p in primitive.params
        )
        lines.append(f"- `{primitive.name}({params})`: {primitive.description}")
    return "\n".join(lines) + "\n"


def _episodes(episodes: Sequence[Path]) -> str:
    if not episodes:
        return "## Recorded episodes\n\nNone recorded yet.\n"
    listed = "\n".join(f"- `{path.resolve()}`" for path in episodes)
    return (
        "## Recorded episodes\n\nReview these to check your programs' decisions:\n\n"
        + listed
        + "\n"
    )
