"""Online PARTS training: rollouts with residuals switched in, a replay per bottleneck, TD3+BC.

    while budget left and no stop:   run an episode (base + residuals, restaging practice)
      after every attempt:           replay file written (durable) -> learner updates
                                     -> metrics -> checkpoint every `checkpoint_every` attempts
    at the end:                      checkpoint, history phase, learning-curve PNG

Updates run between attempts; their wall-clock time is not robot time, so it is not
charged. A resumed run reloads every recorded attempt and the current checkpoint.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from parts_cli.backends.protocol import operator_stop_requested
from parts_cli.checkpoints import (
    check_owner,
    current_checkpoint,
    load_networks,
    read_config,
    save_checkpoint,
)
from parts_cli.errors import InputError
from parts_cli.evaluation.local_curve import CurvePoint, read_local_curve
from parts_cli.learner.metrics import MetricsLog, plot_learning_curve
from parts_cli.learner.networks import make_networks
from parts_cli.learner.td3bc import Networks, check_finite, td3bc_update
from parts_cli.policy.residual import ResidualDims
from parts_cli.replay import AttemptRecord, ReplayBuffer, ReplayStore
from parts_cli.rollout.loop import AttemptSummary, RolloutHooks, RolloutMode, Runtime
from parts_cli.rollout.session import Session
from parts_cli.runs import (
    MAX_DURATION_S,
    BudgetLedger,
    RunLock,
    append_history,
    read_history,
    run_robot_config,
)


class TrainConfig(BaseModel):
    """A training run's settings (saved as the run folder's config.json)."""

    model_config = ConfigDict(extra="forbid")

    contracts: list[str] = Field(description="Contract files, one per bottleneck of the task.")
    backend: str = Field(
        default="sim", description="`sim`, or `module:Class` for an in-process robot."
    )
    base_policy: str | None = Field(
        default=None, description="Base-policy checkpoint; None: the shipped one."
    )
    robot_config: str | None = Field(
        default=None,
        description="The robot configuration file (safety limits) an in-process robot ran with "
        "as the run started; resume and evaluation apply the run's copy of it "
        "(robot_config.yaml in the run folder).",
    )
    seed: int = Field(default=0, ge=0, description="Seeds episodes, exploration and the networks.")
    budget_s: float = Field(
        default=1200.0,
        gt=0,
        le=MAX_DURATION_S,
        description="Total rollout budget (robot seconds), at most 1000 h.",
    )
    checkpoint_every: int = Field(
        default=25, ge=1, description="Checkpoint after this many attempts."
    )
    torch_threads: int = Field(default=1, ge=1, description="CPU threads for the learner.")
    approach_timeout_s: float | None = Field(
        default=15.0,
        gt=0,
        description="Restage when the base has not reached an entry for this long (charged; None: never).",
    )


EPISODE_SEED_BASE = 100_000  # training episodes: 100000 + 10000 * seed + episode


@dataclass
class TrainStatus:
    """What the live display shows, updated after every attempt."""

    run_dir: Path
    budget_total_s: float
    budget_spent_s: float
    attempts: int = 0
    successes: int = 0
    recent: list[bool] = field(default_factory=list)  # the last 20 outcomes
    updates: int = 0
    losses: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0
    phase_spent_s: float = 0.0  # budget spent in this phase (ETA is measured on it)
    end_reason: str = ""
    left_out: int = 0  # attempts with non-finite data, recorded but not learned from

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0

    @property
    def recent_rate(self) -> float:
        return sum(self.recent) / len(self.recent) if self.recent else 0.0

    @property
    def eta_s(self) -> float | None:
        if self.phase_spent_s <= 0:
            return None
        return (
            self.wall_s / self.phase_spent_s * max(self.budget_total_s - self.budget_spent_s, 0.0)
        )


def learner_records(
    run_dir: Path, contract: str, online: list[AttemptRecord]
) -> list[AttemptRecord]:
    """What the learner trains on: after a retraining (redeploy), the curated replay D~_k plus
    the attempts recorded since; otherwise every online attempt of the run."""
    from parts_cli.learner.retrain import redeploy_records

    redeployed = redeploy_records(run_dir, contract)
    return online if redeployed is None else redeployed


class OnlineTrainer:
    """One online phase of a run folder (new or resumed)."""

    def __init__(
        self,
        run_dir: Path,
        config: TrainConfig,
        session: Session,
        ledger: BudgetLedger,
        lock: RunLock | None = None,
    ) -> None:
        # The run's lock before anything is read: loading the replay removes leftover temporaries.
        self.lock = lock if lock is not None else RunLock(run_dir, "training", join=True)
        torch.set_num_threads(config.torch_threads)
        self.run_dir, self.config, self.session, self.ledger = run_dir, config, session, ledger
        self.contracts = {contract.name: contract for contract in session.contracts}
        self.stores = {name: ReplayStore(run_dir / "replay" / name) for name in self.contracts}
        recorded = {name: store.load() for name, store in self.stores.items()}
        self.networks, self.dims = self._networks()
        # Attempts recorded after the current checkpoint's networks had learned from them (a
        # kill -9 between checkpoints): the phase starts by running their updates again.
        through = self._learned_through(recorded)
        self.buffers = {name: ReplayBuffer() for name in self.contracts}
        self._catch_up: list[tuple[str, AttemptRecord]] = []
        for name in self.contracts:
            records = learner_records(run_dir, name, recorded[name])
            missed = sum(1 for record in recorded[name] if record.attempt_id > through[name])
            for record in records[: len(records) - missed]:
                self.buffers[name].add(record)
            self._catch_up += [(name, record) for record in records[len(records) - missed :]]
        self._catch_up.sort(key=lambda item: float(item[1].meta.get("budget_spent_s", 0.0)))
        self.learned_through = through
        self.phase_id = len(read_history(run_dir)) + 1
        self.generator = torch.Generator().manual_seed(config.seed * 7919 + self.phase_id)
        self.metrics = MetricsLog(run_dir)
        attempts = sum(len(records) for records in recorded.values())
        successes = sum(record.success for records in recorded.values() for record in records)
        self.status = TrainStatus(run_dir, ledger.total_s, ledger.spent_s, attempts, successes)
        self.status.updates = sum(nets.updates for nets in self.networks.values())
        self.held_out = read_local_curve(run_dir)  # checked now: a damaged one changes nothing
        self.stop_requested: Callable[[], bool] = lambda: False
        self.on_progress: Callable[[TrainStatus], None] = lambda status: None
        # More learning after each attempt's TD3+BC updates, and more saved with each checkpoint
        # (EXPO-FT fine-tunes the base policy: parts_cli.learner.backbone).
        self.learn_hooks: list[Callable[[str], dict[str, float]]] = []
        self.checkpoint_hooks: list[Callable[[Path], None]] = []

    def _networks(self) -> tuple[dict[str, Networks], dict[str, ResidualDims]]:
        networks, dims = {}, {}
        checkpoint = current_checkpoint(self.run_dir)  # damaged: refused, never started afresh
        for name, contract in self.contracts.items():
            if checkpoint is not None:  # one without this contract's networks is refused too
                networks[name], dims[name] = load_networks(
                    self.run_dir, name, contract.learner, checkpoint
                )
                check_owner(checkpoint / name, contract)  # and one of another contract or task
            else:
                dims[name] = self.session.residual_dims(contract)
                networks[name] = make_networks(dims[name], contract.learner, seed=self.config.seed)
        return networks, dims

    def _learned_through(self, recorded: dict[str, list[AttemptRecord]]) -> dict[str, int]:
        """Per bottleneck, the last recorded attempt whose updates the current networks hold:
        the checkpoint says (`learned_through`); without a checkpoint, none; a checkpoint from
        before the field was saved is taken to hold every recorded attempt."""
        checkpoint = current_checkpoint(self.run_dir)
        through = {}
        for name in self.contracts:
            last = max((record.attempt_id for record in recorded[name]), default=-1)
            if checkpoint is None:
                through[name] = -1
                continue
            saved = read_config(checkpoint / name).get("learned_through")
            value = saved.get(name) if isinstance(saved, dict) else None
            through[name] = int(value) if isinstance(value, int) else last
        return through

    def _redo_missed_updates(self) -> None:
        """The learning of the attempts recorded after the current checkpoint, done again in
        their recorded order (each attempt's updates on the replay as it then stood), then a
        checkpoint: a run killed between checkpoints resumes with every attempt learned from."""
        pending, self._catch_up = self._catch_up, []
        for name, record in pending:
            self._add(name, record)
            losses = self._learn(name)
            for hook in self.learn_hooks:
                losses.update(hook(name))
            self.status.losses = losses or self.status.losses
            self.learned_through[name] = record.attempt_id
        if pending:
            self.status.updates = sum(nets.updates for nets in self.networks.values())
            self.checkpoint()

    def run(self, release: bool = True) -> TrainStatus:
        """Roll out and learn until the budget is spent or a stop is requested. One process at a
        time in a run folder: the trainer holds the run's lock from its making (a second `parts
        train --resume` or `parts retrain` of the run is refused) until the end of the run, or
        with `release=False` until `self.lock.release()` (the CLI: the end of the command)."""
        if not self.lock.held:  # run again after a release
            self.lock = RunLock(self.run_dir, "training", join=True)
        try:
            return self._run()
        finally:
            if release:
                self.lock.release()

    def _run(self) -> TrainStatus:
        if self.metrics.handle.closed:  # run again after an earlier run closed it
            self.metrics = MetricsLog(self.run_dir)
        start_wall, start_spent = time.perf_counter(), self.ledger.spent_s
        self._redo_missed_updates()
        actors = {name: nets.actor for name, nets in self.networks.items()}
        backend = self.session.backend
        hooks = RolloutHooks(
            on_attempt=self._on_attempt,
            # Ctrl-C (the CLI's), or the robot's operator (`s` at the robot server's terminal)
            should_stop=lambda: self.stop_requested() or operator_stop_requested(backend),
            budget=self.ledger,
            record=True,
            approach_timeout_s=self.config.approach_timeout_s,
        )
        rng = np.random.default_rng([self.config.seed, self.phase_id])
        runtime = Runtime(
            backend,
            self.session.base_policy,
            self.session.selector,
            self.session.bottlenecks(actors, exploration=True),
            RolloutMode.train,
            hooks,
            rng,
        )
        phase = {
            "id": self.phase_id,
            "kind": "online",
            "budget_start_s": start_spent,
            "started": time.time(),
        }
        reason = "budget"
        self._wall = lambda: time.perf_counter() - start_wall
        self._start_spent = start_spent
        while not self.ledger.exhausted:
            seed = EPISODE_SEED_BASE + 10_000 * self.config.seed + self.ledger.episodes
            self.ledger.episodes += 1
            result = runtime.run_episode(seed)
            if result.end_reason in ("stopped", "reset_failed", "reset_failures"):
                reason = result.end_reason
                break
        self.ledger.save()
        self.checkpoint()
        phase.update(budget_end_s=self.ledger.spent_s, ended=time.time(), end_reason=reason)
        phase.update(
            attempts=self.status.attempts, updates=self.status.updates, wall_s=self._wall()
        )
        append_history(self.run_dir, phase)
        plot_learning_curve(self.run_dir, self.all_records(), curve=self._held_out_curve())
        self.metrics.close()
        self.status.end_reason = reason
        # the ledger's figures, with the time the episode ran on after its last attempt
        self.status.budget_spent_s = self.ledger.spent_s
        self.status.phase_spent_s = self.ledger.spent_s - start_spent
        self.status.wall_s = self._wall()
        return self.status

    def _on_attempt(self, summary: AttemptSummary, record: AttemptRecord | None) -> None:
        assert record is not None
        name = summary.contract
        record.meta.update(budget_spent_s=self.ledger.spent_s, phase=self.phase_id)
        self.stores[name].write(record)  # durable before anything else happens
        self._add(name, record)
        self.ledger.save()
        losses = self._learn(name)
        for hook in self.learn_hooks:
            losses.update(hook(name))
        self.learned_through[name] = record.attempt_id
        status = self.status
        status.attempts += 1
        status.successes += int(summary.success)
        status.recent = (status.recent + [summary.success])[-20:]
        status.updates = sum(nets.updates for nets in self.networks.values())
        status.losses = losses or status.losses
        status.budget_spent_s = self.ledger.spent_s
        status.wall_s = self._wall()
        status.phase_spent_s = self.ledger.spent_s - self._start_spent
        self.metrics.attempt(record, summary, status.updates, losses)
        if status.attempts % self.config.checkpoint_every == 0:
            self.checkpoint()
        self.on_progress(status)

    def _add(self, name: str, record: AttemptRecord) -> None:
        """Into the bottleneck's buffer; one the buffer leaves out as non-finite is counted."""
        buffer = self.buffers[name]
        before = buffer.left_out
        buffer.add(record)
        self.status.left_out += buffer.left_out - before

    def _learn(self, name: str) -> dict[str, float]:
        """`updates_per_attempt` TD3+BC updates once `warmup_attempts` attempts are recorded."""
        learner, buffer = self.contracts[name].learner, self.buffers[name]
        if len(buffer.attempts) < max(learner.warmup_attempts, 1):
            return {}
        info: dict[str, float] = {}
        for _ in range(learner.updates_per_attempt):
            info.update(  # the latest of each: the actor's are logged even when its delay
                td3bc_update(  # does not divide the updates
                    self.networks[name],
                    buffer.sample(learner.batch_size, self.generator),
                    learner,
                    self.generator,
                )
            )
        check_finite(info, self.networks[name], name)
        return info

    def checkpoint(self) -> None:
        """Save the networks as `ckpt_<attempts>` and make it current; nothing when the current
        checkpoint already holds them (the same attempts and updates)."""
        current = current_checkpoint(self.run_dir)
        if current is not None and self._saved_in(current):
            return
        info = {
            "attempts": self.status.attempts,
            "budget_spent_s": self.ledger.spent_s,
            "phase": self.phase_id,
            "learned_through": dict(self.learned_through),
        }
        label = f"ckpt_{self.status.attempts:06d}"
        hooks = self.checkpoint_hooks

        def extra(folder: Path) -> None:
            for hook in hooks:
                hook(folder)

        save_checkpoint(
            self.run_dir, label, self.networks, self.dims, info, extra if hooks else None
        )

    def _saved_in(self, checkpoint: Path) -> bool:
        for name, nets in self.networks.items():
            if not (checkpoint / name).is_dir():
                return False
            saved = read_config(checkpoint / name)
            now = (self.status.attempts, nets.updates)
            if (saved.get("attempts"), saved.get("updates")) != now:
                return False
        return True

    def _held_out_curve(self) -> list[CurvePoint]:
        """The held-out points `parts eval --local` saved, read again (one may have run beside
        this phase); the ones checked at the start where the file is now unreadable."""
        try:
            return read_local_curve(self.run_dir)
        except InputError:
            return self.held_out

    def all_records(self) -> list[AttemptRecord]:
        """Every online attempt of the run (all phases), in budget order."""
        from parts_cli.learner.curation import read_run_replay

        return read_run_replay(self.run_dir, list(self.contracts))


def robot_config_option(config: TrainConfig, run_dir: Path | None = None) -> dict[str, Path]:
    """`open_session`'s `robot_config` keyword for a run's config (none when it has none): the
    file it names, or, for the run in `run_dir`, the copy the run keeps (`run_robot_config`)."""
    path = (
        run_robot_config(run_dir, config.robot_config)
        if run_dir is not None
        else (None if config.robot_config is None else Path(config.robot_config))
    )
    return {} if path is None else {"robot_config": path}
