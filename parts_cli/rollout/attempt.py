"""One attempt of one bottleneck: residual chunks, the executed commands, the chunk transitions.

    entry (selector fires) -> residual chunk U for the base's chunk in flight
    |<-- its remaining rows of A-bar + B*M*u -->| query -> next U | ... verdict or motion budget

The base keeps its own query schedule: at the entry the residual is computed for the chunk
already running (state s = (z of that chunk's query, p at the entry)) and corrects it from
its current row k on, so the attempt's first transition may hold fewer than E steps; every
later one starts at a base query with s = (z, p) of that query. The first transition sees
that chunk from row k on (A-bar[k:], its last row repeated to C rows), and U's row 0 corrects
row k: in every transition the actor and the critic see U row-aligned with what runs next. A zero residual therefore
sends the base's own actions, step for step (noise steering is the exception: it needs a
fresh query to choose that query's x_0).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from parts_cli.backends.protocol import Observation
from parts_cli.contract.models import Contract
from parts_cli.policy.protocol import BaseChunk
from parts_cli.policy.residual import ResidualActor
from parts_cli.programs.interfaces import ResetProgram, Verifier
from parts_cli.replay import AttemptRecord
from parts_cli.rollout.composition import ActionLayout, ResidualSmoother, compose_command, is_finite


@dataclass
class Bottleneck:
    """What the runtime needs of one contract: layout, programs and (maybe) a residual actor."""

    contract: Contract
    layout: ActionLayout
    verifier: Verifier
    reset: ResetProgram
    entry_holds: Callable[[Observation], bool]  # the entry predicate now (for retry-in-place)
    actor: ResidualActor | None = None  # None: a zero residual (base-only, dry-run)
    exploration_std: float = 0.0  # Gaussian noise on U before clipping (training only)
    restage_seed: int = 0  # next seed the runtime passes to backend.restage
    # Noise steering (DSRL): U picks the base's initial noise x_0 = noise_bound * U (C, A)
    # instead of being added to the base's actions; None: a residual (PARTS).
    noise_bound: float | None = None

    def seed_restages(self, seed: int) -> None:
        """Restages of this episode use seeds seed, seed + 1, ... (the reset program's too)."""
        self.restage_seed = seed
        if hasattr(self.reset, "seed"):  # the generated reset program restages itself
            self.reset.seed = seed + 100  # type: ignore[attr-defined]
            self.reset.restages = 0  # type: ignore[attr-defined]

    def next_restage_seed(self) -> int:
        self.restage_seed += 1
        return self.restage_seed - 1

    @property
    def name(self) -> str:
        return self.contract.name

    @property
    def passive(self) -> bool:
        """A zero residual without exploration: the attempt observes, the base acts unchanged."""
        return self.actor is None and self.exploration_std == 0.0 and self.noise_bound is None

    def max_steps(self, control_hz: float) -> int:
        """The attempt's motion budget in control steps."""
        budget = self.contract.budget
        if budget.max_s is not None:
            return max(1, round(budget.max_s * control_hz))
        return budget.max_steps if budget.max_steps is not None else round(10.0 * control_hz)


def residual_chunk(
    bottleneck: Bottleneck, chunk: BaseChunk, proprio: np.ndarray, noise: np.ndarray | None = None
) -> np.ndarray:
    """U (C, d_k) for one query: the actor's output plus exploration noise, clipped to [-1, 1]."""
    chunk_size, dim = chunk.actions.shape[0], bottleneck.layout.residual_dim
    if bottleneck.actor is None:
        residual = np.zeros((chunk_size, dim), dtype=np.float32)
    else:
        with torch.no_grad():
            state = torch.as_tensor(np.concatenate([chunk.features, proprio]), dtype=torch.float32)[
                None
            ]
            nominal = torch.as_tensor(chunk.actions, dtype=torch.float32)[None]
            residual = bottleneck.actor(state, nominal)[0].numpy()  # (C, d_k)
    if noise is not None:
        residual = residual + noise  # (C, d_k) + (d_k,): the same offset on every row
    # NaN passes np.clip unchanged, so the guard downstream still sees it.
    return np.clip(residual, -1.0, 1.0).astype(np.float32)


class ExplorationNoise:
    """Gaussian exploration noise eps ~ N(0, sigma) on U, one draw per chunk, AR(1) across chunks.

        eps_0 ~ N(0, sigma);   eps_j = rho * eps_{j-1} + sqrt(1 - rho^2) * N(0, sigma)

    Each draw is added to every row of its chunk (a chunk is one action of the chunk-level
    MDP; white noise per control step would average out in a lagging actuator such as a
    gripper). rho = exp(-chunk duration / tau) with tau the contract's
    `learner.exploration_correlation_s`; the default tau = 0 draws each chunk independently
    (on the LEGO sim an offset held over a whole attempt also perturbs the approach, where
    the base reacts to it, and learned much worse). A task whose correction must be held
    longer than a chunk to show its effect may set tau to a few seconds.
    """

    def __init__(self, sigma: float, rho: float, dim: int, rng: np.random.Generator) -> None:
        self.sigma, self.rho, self.dim, self.rng = sigma, rho, dim, rng
        self.previous: np.ndarray | None = None

    def __call__(self) -> np.ndarray | None:
        if self.sigma <= 0.0:
            return None
        fresh = self.rng.normal(0.0, self.sigma, self.dim)
        if self.previous is not None:
            fresh = self.rho * self.previous + np.sqrt(1.0 - self.rho**2) * fresh
        self.previous = fresh
        return fresh


@dataclass
class _Transition:
    state: np.ndarray  # (S,)
    nominal: np.ndarray  # (C, A)
    residual: np.ndarray  # (C, d)
    rewards: np.ndarray  # (C,)
    first_row: int = 0  # the base chunk's row that U's row 0 corrects
    steps: int = 0


@dataclass
class Attempt:
    """The live attempt: chunk transitions so far and the step counters."""

    bottleneck: Bottleneck
    start_time: float
    max_steps: int
    rng: np.random.Generator
    chunk_s: float  # robot seconds between base queries: E / control rate
    steps: int = 0
    transitions: list[_Transition] = field(default_factory=list)
    failed_by_guard: bool = False
    corrected: bool = False  # some command sent differed from the base's own action

    def __post_init__(self) -> None:
        layout = self.bottleneck.layout
        self.smoother = ResidualSmoother(layout.smoothing, layout.residual_dim)
        tau = self.bottleneck.contract.learner.exploration_correlation_s
        rho = float(np.exp(-self.chunk_s / tau)) if tau > 0 else 0.0
        self.noise = ExplorationNoise(
            self.bottleneck.exploration_std, rho, layout.residual_dim, self.rng
        )

    def new_chunk(self, chunk: BaseChunk, obs: Observation, first_row: int = 0) -> None:
        """Open a transition for `chunk` from its row `first_row` on (0 at a base query; the
        chunk in flight's current row at the entry) and compute its residual chunk."""
        if first_row:
            rows = np.minimum(
                np.arange(first_row, first_row + len(chunk.actions)), len(chunk.actions) - 1
            )
            chunk = BaseChunk(actions=chunk.actions[rows], features=chunk.features)
        state = np.concatenate([chunk.features, obs.proprio]).astype(np.float32)
        residual = residual_chunk(self.bottleneck, chunk, obs.proprio, self.noise())
        rewards = np.zeros(chunk.actions.shape[0], dtype=np.float32)
        self.transitions.append(
            _Transition(state, chunk.actions.astype(np.float32), residual, rewards, first_row)
        )

    def steering_noise(self) -> np.ndarray | None:
        """x_0 (C, A) for the base's next query when this bottleneck steers its noise."""
        bound = self.bottleneck.noise_bound
        if bound is None:
            return None
        return (bound * self.transitions[-1].residual).astype(np.float32)

    def command(self, base_action: np.ndarray, row: int) -> np.ndarray | None:
        """The command for row `row` of the current chunk; None when it is not finite."""
        transition = self.transitions[-1]
        if self.bottleneck.noise_bound is not None:  # the base's own action, from steered noise,
            layout = self.bottleneck.layout  # within the contract's clip as any other command
            steered = compose_command(base_action, np.zeros(len(layout.mask_index)), layout)
            return steered if is_finite(steered) else None
        residual_row = self.smoother(transition.residual[row - transition.first_row])
        command = compose_command(base_action, residual_row, self.bottleneck.layout)
        if not is_finite(command):
            return None
        if not self.corrected and residual_row.any():  # a zero row composes the plain command
            plain = compose_command(
                base_action, np.zeros_like(residual_row), self.bottleneck.layout
            )
            self.corrected = not np.array_equal(command, plain)  # the clip applies to both
        return command

    def executed(self) -> None:
        """One control step of the attempt ran."""
        self.steps += 1
        self.transitions[-1].steps += 1

    @property
    def out_of_budget(self) -> bool:
        return self.steps >= self.max_steps

    def record(self, success: bool, source: str, meta: dict[str, Any]) -> AttemptRecord:
        """The attempt as replay: reward 1 on the last executed step of a success, else all zero."""
        last = self.transitions[-1]
        if success:
            last.rewards[max(last.steps - 1, 0)] = 1.0
        states = np.stack([t.state for t in self.transitions])
        nominal = np.stack([t.nominal for t in self.transitions])
        done = np.zeros(len(self.transitions), dtype=np.float32)
        done[-1] = 1.0
        return AttemptRecord(
            contract=self.bottleneck.name,
            states=states,
            nominal=nominal,
            residual=np.stack([t.residual for t in self.transitions]),
            rewards=np.stack([t.rewards for t in self.transitions]),
            steps=np.asarray([t.steps for t in self.transitions], dtype=np.int32),
            done=done,
            next_states=np.concatenate([states[1:], states[-1:]]),  # terminal row: unused
            next_nominal=np.concatenate([nominal[1:], nominal[-1:]]),
            success=success,
            source=source,
            meta=meta,
        )
