"""Smoke test of program files, run in a SUBPROCESS before any of them is imported in-process
(`parts_cli.programs.check` starts that process and reads its verdict).

`check_file` imports one file, whose class (`ContractSelector`, `ContractVerifier`,
`ContractReset`) must implement the methods of its interface with the same parameters,
and runs it on synthetic observations built from the task's signal catalogue (the reset
program against a tiny fake backend): no exceptions, the right return types, and a
verifier that ends an attempt by its motion budget.
"""

from __future__ import annotations

import importlib.util
import inspect
import math
import random
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from parts_cli.backends.protocol import MotionResult, Observation, TaskReport
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.contract.predicate import compile_expression
from parts_cli.programs.interfaces import (
    Judgement,
    ResetProgram,
    ResetResult,
    Selector,
    Verdict,
    Verifier,
)

PROTOCOLS: dict[str, tuple[str, type]] = {
    "selector.py": ("ContractSelector", Selector),
    "verifier.py": ("ContractVerifier", Verifier),
    "reset.py": ("ContractReset", ResetProgram),
}


def published_names(spec: TaskSpec) -> list[str]:
    """Signal names as observations carry them (`<arm>.<name>` for per-arm signals)."""
    names: list[str] = []
    for signal in spec.signals:
        names.extend(
            [f"{arm}.{signal.name}" for arm in spec.arms] if signal.per_arm else [signal.name]
        )
    return names


def synthetic_observations(spec: TaskSpec, count: int, seed: int, mode: str) -> list[Observation]:
    """`count` observations at control rate; values all 0, all 1, or random per signal unit."""
    rng = random.Random(seed)
    rates = {s.name: s.rate_hz for s in spec.signals}
    units = {s.name: s.unit for s in spec.signals}
    observations = []
    for index in range(count):
        time = index / spec.control_hz
        signals: dict[str, float] = {}
        times: dict[str, float] = {}
        for name in published_names(spec):
            bare = name if name in units else name.split(".", 1)[1]
            signals[name] = _value(units[bare], mode, rng)
            rate = rates[bare]
            times[name] = math.floor(time * rate) / rate if rate else time
        proprio = np.zeros(6 * len(spec.arms), dtype=np.float32)
        observations.append(Observation(time, proprio, signals, times))
    return observations


def _value(unit: str, mode: str, rng: random.Random) -> float:
    if mode in ("zeros", "ones"):
        return 0.0 if mode == "zeros" else 1.0
    if unit == "bool":
        return float(rng.random() < 0.5)
    return rng.uniform(0.0, 0.2) if unit == "m" else rng.uniform(0.0, 1.0)


class SmokeHuman:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    def label(self, subtask: str, evidence: dict[str, Any]) -> bool:
        self.calls.append(("label", subtask))
        return True

    def restore_scene(self, subtask: str, reason: str) -> bool:
        self.calls.append(("restore_scene", subtask))
        return True


class SmokeBackend:
    """A tiny fake backend: primitives succeed in a few steps unless named in `fail`."""

    def __init__(self, spec: TaskSpec, obs: Observation, fail: set[str] | None = None) -> None:
        self.spec = spec
        self.human = SmokeHuman()
        self.obs = obs
        self.fail = fail or set()
        self.calls: list[tuple[str, str, int, dict[str, float]]] = []  # primitive calls
        self.restaged: list[tuple[str, int]] = []

    def reset(self, seed: int) -> Observation:
        return self.obs

    def observe(self) -> Observation:
        return self.obs

    def step(self, action: np.ndarray) -> Observation:
        return self.obs

    def primitive(self, name: str, arm: str, max_steps: int, **params: float) -> MotionResult:
        self.calls.append((name, arm, max_steps, dict(params)))
        if name in self.fail:
            return MotionResult(ok=False, steps=max_steps, message=f"{name} blocked")
        return MotionResult(ok=True, steps=min(3, max_steps))

    def restage(self, subtask: str, seed: int) -> Observation:
        self.restaged.append((subtask, seed))
        return self.obs

    def robot_time(self) -> float:
        return self.obs.time

    def ground_truth(self, subtask: str, arm: str) -> bool | None:
        return None

    def task_report(self) -> TaskReport:
        return TaskReport(progress=0.0, success=False, completion_s=None, stages={})

    def close(self) -> None:
        pass


def interface_problems(cls: type, protocol: type) -> list[str]:
    """Methods of `protocol` that `cls` lacks or declares with other parameters."""
    problems = []
    for name, wanted in vars(protocol).items():
        if name.startswith("_") or not inspect.isfunction(wanted):
            continue
        method = getattr(cls, name, None)
        if not callable(method):
            problems.append(f"{cls.__name__}.{name} is missing")
            continue
        expected = list(inspect.signature(wanted).parameters)
        found = list(inspect.signature(method).parameters)
        if found != expected:
            problems.append(f"{cls.__name__}.{name}{tuple(found)} should take {tuple(expected)}")
    return problems


def _streams(spec: TaskSpec, count: int) -> list[list[Observation]]:
    return [
        synthetic_observations(spec, count, seed, mode)
        for seed, mode in enumerate(("zeros", "ones", "random", "random"))
    ]


def entry_observations(contract: Contract, spec: TaskSpec, count: int) -> list[Observation] | None:
    """`count` consecutive observations on which the contract's entry holds, if a random
    search over the catalogue finds such signal values; None otherwise."""
    entry = compile_expression(contract.entry.when, spec, contract.arm, contract=contract.name)
    for seed in range(2000):
        candidate = synthetic_observations(spec, 1, seed, "random")[0]
        if entry.truth(candidate.signals):
            stream = synthetic_observations(spec, count, seed, "random")
            for obs in stream:
                obs.signals = dict(candidate.signals)
            return stream
    return None


def smoke_selector(program: Any, contract: Contract, spec: TaskSpec) -> list[str]:
    for stream in _streams(spec, 24):
        program.reset()
        for obs in stream:
            name = program.select(obs)
            if name is not None and name != contract.name:
                return [f"select() returned {name!r}; expected None or {contract.name!r}"]
            if name is not None:
                program.attempt_ended(name, False)
                program.rearm(name)
    frames = contract.entry.frames
    holding = entry_observations(contract, spec, 2 * frames + 2)
    if holding is None:
        return []
    program.reset()
    names = [program.select(obs) for obs in holding]
    wrong = [name for name in names if name not in (None, contract.name)]
    if wrong:
        return [f"select() returned {wrong[0]!r}; expected None or {contract.name!r}"]
    if contract.name not in names:
        return [f"select() never activated while the entry held for {len(holding)} frames"]
    return []


def _budget_steps(contract: Contract, spec: TaskSpec) -> int:
    if contract.budget.max_s is not None:
        return math.ceil(contract.budget.max_s * spec.control_hz) + 2
    return (contract.budget.max_steps or 0) + 2


def smoke_verifier(program: Any, contract: Contract, spec: TaskSpec) -> list[str]:
    steps = _budget_steps(contract, spec)
    for stream in _streams(spec, steps + 1):
        program.start(stream[0])
        judgement = None
        for index, obs in enumerate(stream[1:], start=1):
            judgement = program.verify(obs, index)
            if not isinstance(judgement, Judgement) or not isinstance(judgement.verdict, Verdict):
                return [f"verify() returned {judgement!r}; expected a Judgement with a Verdict"]
            if not isinstance(judgement.evidence, dict):
                return ["verify() returned evidence that is not a dict"]
            if judgement.verdict is not Verdict.PENDING:
                break
        if judgement is None or judgement.verdict is Verdict.PENDING:
            return [f"verify() still PENDING after the motion budget ({steps - 2} steps)"]
    return []


def smoke_reset(program: Any, contract: Contract, spec: TaskSpec) -> list[str]:
    for stream in _streams(spec, 2):
        backend = SmokeBackend(spec, stream[-1])
        program.start(stream[0])
        for success in (True, False):
            for retries, entry_holds in ((0, True), (0, False), (99, True)):
                result = program.reset(backend, stream[-1], success, retries, entry_holds)
                if not isinstance(result, ResetResult) or not isinstance(result.ok, bool):
                    return [f"reset() returned {result!r}; expected a ResetResult"]
    return []


SMOKE = {"selector.py": smoke_selector, "verifier.py": smoke_verifier, "reset.py": smoke_reset}


def check_file(path: Path, contract: Contract, spec: TaskSpec) -> list[str]:
    """Import one program file, check its interface and run its smoke test."""
    class_name, protocol = PROTOCOLS[path.name]
    module_spec = importlib.util.spec_from_file_location(f"parts_smoke_{path.stem}", path)
    if module_spec is None or module_spec.loader is None:
        return [f"{path.name}: cannot be imported"]
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except BaseException as error:  # an agent's file may raise anything on import
        return [f"{path.name}: import failed: {_last_frame(error)}"]
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        return [f"{path.name}: defines no class {class_name}"]
    problems = [f"{path.name}: {p}" for p in interface_problems(cls, protocol)]
    if problems:
        return problems
    try:
        program = cls(contract, spec)
        return [f"{path.name}: {p}" for p in SMOKE[path.name](program, contract, spec)]
    except BaseException as error:
        return [f"{path.name}: smoke test raised {_last_frame(error)}"]


def _last_frame(error: BaseException) -> str:
    frames = traceback.extract_tb(error.__traceback__)
    where = f" (line {frames[-1].lineno} of {Path(frames[-1].filename).name})" if frames else ""
    return f"{type(error).__name__}: {error}{where}"
