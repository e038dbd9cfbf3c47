"""Everything a rollout needs, built once from contract files: backend, base policy, programs.

`open_session` is what `parts train`, `parts dry-run` and `parts eval` call; tests build a
`Session` from a fake backend and base policy directly.
"""

from __future__ import annotations

import socket
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from parts_cli.backends.protocol import Backend, Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.contract.models import Contract
from parts_cli.contract.predicate import CompiledExpression, compile_expression
from parts_cli.errors import InputError
from parts_cli.policy.protocol import BasePolicy
from parts_cli.policy.residual import ResidualActor, ResidualDims
from parts_cli.programs.interfaces import ResetProgram, Selector, Verifier
from parts_cli.rollout.attempt import Bottleneck
from parts_cli.rollout.composition import action_layout


@dataclass(frozen=True)
class EntryPredicate:
    """The contract's entry predicate on one observation (no frame counting)."""

    expression: CompiledExpression

    def __call__(self, obs: Observation) -> bool:
        return self.expression.truth(obs.signals)


@dataclass(frozen=True)
class SessionArgs:
    """What `open_session` was called with (plain data: a worker process can reopen it)."""

    contract_paths: tuple[str, ...]
    backend: str
    base_policy: str | None
    seed: int
    program_paths: tuple[str, ...] | None
    robot_config: str | None = None


@dataclass
class Session:
    spec: TaskSpec
    backend: Backend
    base_policy: BasePolicy
    contracts: list[Contract]
    selector: Selector
    verifiers: dict[str, Verifier]
    resets: dict[str, ResetProgram]
    programs: object | None = None  # the ProgramSet (copy_to(run_dir)), when loaded from files
    opened_with: SessionArgs | None = None  # set by open_session; None for hand-built sessions
    # Contracts whose actor steers the base's initial noise (the DSRL baseline), with the bound.
    noise_steering: dict[str, float] = field(default_factory=dict)
    # Contracts whose critic is Q(s, A-bar, U), the nominal chunk an input (EXPO-FT's).
    critic_sees_nominal: set[str] = field(default_factory=set)

    def bottlenecks(
        self, actors: dict[str, ResidualActor] | None = None, exploration: bool = False
    ) -> dict[str, Bottleneck]:
        """One runtime bottleneck per contract, with its actor (or a zero residual)."""
        actors = actors or {}
        result = {}
        for contract in self.contracts:
            entry = compile_expression(
                contract.entry.when,
                self.spec,
                contract.arm,
                contract=contract.name,
                field="entry.when",
            )
            result[contract.name] = Bottleneck(
                contract=contract,
                layout=action_layout(contract, self.spec),
                verifier=self.verifiers[contract.name],
                reset=self.resets[contract.name],
                entry_holds=EntryPredicate(entry),
                actor=actors.get(contract.name),
                exploration_std=contract.learner.exploration_noise if exploration else 0.0,
                noise_bound=self.noise_steering.get(contract.name),
            )
        return result

    def residual_dims(self, contract: Contract) -> ResidualDims:
        """The network sizes of `contract`'s residual for this base policy and backend."""
        proprio = np.asarray(self.backend.observe().proprio)
        return ResidualDims(
            feature_dim=self.base_policy.feature_dim,
            proprio_dim=int(proprio.shape[0]),
            chunk_size=self.base_policy.chunk_size,
            action_dim=self.base_policy.action_dim,
            residual_dim=len(contract.action.mask),
            hidden=contract.learner.hidden,
            critic_sees_nominal=contract.name in self.critic_sees_nominal,
        )


def open_backend(name: str, task: str, robot_config: Path | None = None) -> Backend:
    """`sim` (MuJoCo, the default), `remote://HOST:PORT` (a robot server) or `module:Class`
    (behind the guard, with `robot_config`'s limits where given)."""
    from parts_cli.safety import load_robot_config
    from parts_cli.serve import resolve_backend

    config = load_robot_config(robot_config) if robot_config is not None else None
    return resolve_backend(name, task, robot_config=config)


class RobotLinks:
    """The robots of the sessions one command opens, each opened once and shared in turn.

    A robot server lets one client control its robot, so a second link from the same command
    (`parts eval` comparing the base and runs trained on one robot) would be refused as busy:
    sessions naming the same server share its link, however the host is written (`localhost`
    and `127.0.0.1`: `served_address`). A real robot's driver may refuse a second instance, so
    sessions naming the same in-process `module:Class` (and robot configuration) share one
    driver too. The sim is opened per session. `close()` closes every robot opened here once.
    """

    def __init__(self) -> None:
        self._served: dict[tuple[str, int], Backend] = {}  # (IP address, port) -> its link
        self._drivers: dict[tuple[str, str, str], Backend] = {}  # (module:Class, task, config)
        self._opened: list[Backend] = []  # everything opened here, in order

    def open(self, name: str, task: str, robot_config: Path | None = None) -> tuple[Backend, bool]:
        """The backend `name` names, and whether it is new (its opener closes it on failure,
        after `forget`); a robot already opened is shared, once it is seen to run `task`."""
        if name.startswith("remote://"):
            addresses = served_address(name)
            shared = next((self._served[key] for key in addresses if key in self._served), None)
            if shared is None:
                backend = self._opening(open_backend(name, task, robot_config))
                self._served.update(dict.fromkeys(addresses, backend))
                return backend, True
        elif ":" in name and "://" not in name:  # module:Class, as `resolve_backend` tells it
            from parts_cli.safety import load_robot_config
            from parts_cli.serve import resolve_backend

            config = load_robot_config(robot_config) if robot_config is not None else None
            key = (name, task, "" if config is None else config.model_dump_json())
            shared = self._drivers.get(key)
            if shared is None:
                backend = self._opening(resolve_backend(name, task, robot_config=config))
                self._drivers[key] = backend
                return backend, True
        else:
            return self._opening(open_backend(name, task, robot_config)), True
        if shared.spec.name != task:
            raise InputError(f"--backend {name} serves task {shared.spec.name!r}, not {task!r}")
        return shared, False

    def _opening(self, backend: Backend) -> Backend:
        self._opened.append(backend)
        return backend

    def forget(self, backend: Backend) -> None:
        """No longer share `backend` (its opener closes it: a session that failed to open)."""
        self._opened = [opened for opened in self._opened if opened is not backend]
        self._served = {key: link for key, link in self._served.items() if link is not backend}
        self._drivers = {key: bot for key, bot in self._drivers.items() if bot is not backend}

    def close(self) -> None:
        """Close every robot opened here, each once, the last opened first."""
        opened, self._opened = self._opened, []
        self._served.clear()
        self._drivers.clear()
        for backend in reversed(opened):
            backend.close()


def served_address(name: str) -> list[tuple[str, int]]:
    """The (IP address, port) pairs that `remote://HOST:PORT` reaches: its host resolved, its
    port kept. A host that does not resolve is kept as written (lower case): linking to it
    then says why it cannot be reached."""
    from urllib.parse import urlsplit

    from parts_cli.serve.link import parse_ws_url

    parts = urlsplit(parse_ws_url(name, "remote"))  # bad text is an input error here
    host, port = (parts.hostname or ""), parts.port or 0
    try:
        found = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError):  # socket.gaierror is an OSError
        return [(host.lower(), port)]
    return list(dict.fromkeys((str(info[4][0]), port) for info in found))


def open_session(
    contract_paths: Sequence[Path],
    backend: str = "sim",
    base_policy: str | None = None,
    seed: int = 0,
    program_paths: Sequence[Path] | None = None,
    robot_config: Path | None = None,
    links: RobotLinks | None = None,
) -> Session:
    """Load and check the contracts, open the backend and base policy, build the programs.

    Programs are looked up beside each contract (`contracts/<name>/`), or beside
    `program_paths[i]` instead (a resumed run uses the copies in its own folder).
    `robot_config`: the robot configuration an in-process robot (`module:Class`) runs with.
    `links`: where a robot the command has opened already (served, or an in-process driver)
    is shared from, and closed at the end.
    """
    from parts_cli.contract.load import load_contracts
    from parts_cli.programs.loader import load_programs
    from parts_cli.serve import resolve_base_policy
    from parts_cli.tasks import get_task_spec

    paths = [Path(path) for path in contract_paths]
    resolved = [path.resolve() for path in paths]
    twice = next((p for p, r in zip(paths, resolved, strict=True) if resolved.count(r) > 1), None)
    if twice is not None:  # one bottleneck, trained or reviewed as two
        raise InputError(f"--contract: {twice} is given twice")
    contracts = load_contracts(paths)
    tasks = sorted({contract.task for contract in contracts})
    if len(tasks) != 1:
        raise InputError(
            f"--contract: the contracts belong to several tasks ({', '.join(tasks)}); give one task's"
        )
    spec = get_task_spec(tasks[0])
    if links is None:
        robot, new = open_backend(backend, spec.name, robot_config), True
    else:
        robot, new = links.open(backend, spec.name, robot_config)
    try:
        policy = resolve_base_policy(base_policy, robot.spec, seed=seed)
        programs = load_programs(
            contracts, robot.spec, list(program_paths) if program_paths else paths
        )
    except BaseException:  # a bad base policy or program: free the robot (a sim's GL context) now
        close = getattr(robot, "close", None)
        if new and callable(close):  # a shared robot is another session's too
            if links is not None:
                links.forget(robot)
            close()
        raise
    return Session(
        spec=robot.spec,
        backend=robot,
        base_policy=policy,
        contracts=contracts,
        selector=programs.selector,
        verifiers=programs.verifiers,
        resets=programs.resets,
        programs=programs,
        opened_with=SessionArgs(
            tuple(str(path.resolve()) for path in paths),
            backend,
            base_policy,
            seed,
            tuple(str(Path(path).resolve()) for path in program_paths) if program_paths else None,
            str(robot_config) if robot_config is not None else None,
        ),
    )
