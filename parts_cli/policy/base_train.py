"""Supervised fine-tuning of the base policy on demonstrations (flow matching).

`train_base_policy(demos, config)` returns the trained network and the checkpoint
config; `parts base train` wraps it and writes the checkpoint atomically.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError, Problem
from parts_cli.policy.base import BasePolicyConfig
from parts_cli.policy.base_data import DemoSet, chunk_pairs, fit_codec, input_names, kept_inputs
from parts_cli.policy.base_model import FlowPolicyConfig, FlowPolicyNet


class BaseTrainConfig(BaseModel):
    """How `parts base train` fits the base policy."""

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="after")
    def _executes_within_the_chunk(self) -> BaseTrainConfig:
        if self.execute_steps > self.chunk_size:
            raise ValueError(
                f"execute_steps E={self.execute_steps} exceeds chunk_size C={self.chunk_size}"
            )
        return self

    chunk_size: int = Field(default=16, ge=1, description="C: actions per chunk.")
    execute_steps: int = Field(
        default=8, ge=1, description="E: actions executed per query (E <= C)."
    )
    feature_dim: int = Field(default=128, ge=1, description="Z: size of the feature vector z.")
    encoder_hidden: int = Field(default=256, ge=8, description="Encoder width.")
    head_hidden: int = Field(default=256, ge=8, description="Velocity network width.")
    flow_steps: int = Field(default=8, ge=1, description="K: Euler steps at inference.")
    epochs: float = Field(
        default=25.0,  # the shipped lego_sort base's recipe
        gt=0,
        le=1e7,  # hours of steps at most (a test runs until Ctrl-C with 1e6)
        allow_inf_nan=False,
        description="Passes over all (observation, chunk) pairs.",
    )
    batch_size: int = Field(default=256, ge=1, description="Pairs per gradient step.")
    learning_rate: float = Field(
        default=1e-3, gt=0, description="Peak Adam learning rate (cosine decay)."
    )
    weight_decay: float = Field(default=1e-5, ge=0, description="AdamW weight decay.")
    ignore_inputs: list[str] = Field(
        default=["gripper.command"],
        description="Input entries (by name suffix) the policy does not see (its own last command).",
    )
    use_proprio: bool = Field(
        default=False, description="Append proprio to policy_input as network input."
    )
    relative_position: bool = Field(
        default=True,
        description="Express x, y, z, yaw chunks relative to the current end-effector pose.",
    )
    fine_gain: float = Field(
        default=20.0, ge=0, description="Gain of the input's symlog fine channel (0: off)."
    )
    fine_fraction: float = Field(
        default=0.05,
        ge=0,
        description="Symlog scale of relative chunk coordinates, x their std (0: linear).",
    )
    seed: int = Field(default=0, description="Seed of initialisation, batching and flow noise.")
    threads: int = Field(default=2, ge=1, description="torch CPU threads while training.")
    max_minutes: float | None = Field(
        default=None, gt=0, description="Stop early after this wall time."
    )


@dataclass
class TrainProgress:
    """What the progress callback sees after each logged step."""

    step: int
    total_steps: int
    loss: float
    elapsed_s: float


def relative_axes_for(spec: TaskSpec, relative_position: bool) -> list[tuple[int, int]]:
    """Pair each arm's x, y, z, yaw action with its proprio slot (ee x, y, z, yaw per arm, 6 each)."""
    if not relative_position:
        return []
    pairs = []
    for arm_index, arm in enumerate(spec.arms):
        for axis_index, axis in enumerate(("x", "y", "z", "yaw")):
            name = f"{arm}.{axis}"
            if name in spec.action_names():
                pairs.append((spec.action_index(name), arm_index * 6 + axis_index))
    return pairs


def check_demos(demos: DemoSet, spec: TaskSpec) -> None:
    """The demonstrations are of `spec`'s task, with its action space and a usable rate."""
    meta = demos.folder / "meta.json"
    task = demos.meta.get("task")
    if task is not None and task != spec.name:
        raise InputError(
            f"{demos.folder}: demonstrations of task {task!r}, not {spec.name!r}",
            [Problem(what=f"recorded task {task!r}", where=str(meta), field="task",
                     hint=f"pass --task {task}, or demonstrations of {spec.name}")],
        )  # fmt: skip
    rate = demos.meta.get("control_hz", spec.control_hz)
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < rate < 10_000:
        raise InputError(
            f"{meta}: control_hz is {rate!r}, not a rate in Hz",
            [Problem(what="not a positive number", where=str(meta), field="control_hz")],
        )
    if abs(rate - spec.control_hz) > 1e-9:  # C and E count control steps of the task's rate
        raise InputError(
            f"{meta}: demonstrations at {rate:g} Hz, and {spec.name} runs at {spec.control_hz:g} Hz",
            [Problem(what=f"control_hz {rate:g}", where=str(meta), field="control_hz",
                     hint=f"record them at {spec.control_hz:g} Hz")],
        )  # fmt: skip
    if demos.action_names != spec.action_names():
        raise InputError(
            f"{demos.folder}: demonstrations do not match task {spec.name!r}'s action space",
            [
                Problem(
                    what=f"demonstrated actions {demos.action_names}",
                    where=str(demos.folder / "meta.json"),
                    field="action_names",
                    hint=f"task has {spec.action_names()}",
                )
            ],
        )


def _schedule(
    optimizer: torch.optim.Optimizer, total_steps: int
) -> torch.optim.lr_scheduler.LambdaLR:
    warmup = max(1, total_steps // 50)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total_steps - warmup)
        return 0.05 + 0.95 * 0.5 * (1.0 + np.cos(np.pi * min(1.0, progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def train_base_policy(
    demos: DemoSet,
    spec: TaskSpec,
    config: BaseTrainConfig,
    on_progress: Callable[[TrainProgress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[FlowPolicyNet, BasePolicyConfig]:
    """Fit the flow-matching policy to the demonstrations; returns the network and its config.

    Training ends early after the step at which `should_stop()` is true (a Ctrl-C) or
    `config.max_minutes` have passed; `training` in the config records the steps done, the
    steps planned and why it stopped (`stopped_early`: None, `max_minutes` or `interrupted`).
    """
    check_demos(demos, spec)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    relative_axes = relative_axes_for(spec, config.relative_position)
    names = input_names(demos, config.use_proprio)
    keep = kept_inputs(names, tuple(config.ignore_inputs))
    observations, chunks = chunk_pairs(
        demos, config.chunk_size, config.use_proprio, relative_axes, keep
    )
    if len(observations) < 2:  # every pair dropped (deliberate misses), or episodes too short
        raise InputError(
            f"{demos.folder}: the demonstrations leave {len(observations)} (observation, chunk) "
            f"pairs of C={config.chunk_size} to train on",
            [Problem(what="no usable pairs", where=str(demos.folder / "meta.json"),
                     hint="record more or longer episodes, or with a lower --imperfect-rate")],
        )  # fmt: skip
    codec = fit_codec(observations, chunks, relative_axes, config.fine_gain, config.fine_fraction)
    obs_tensor = torch.from_numpy(codec.encode_observation(observations))  # (N, O_net)
    chunk_tensor = torch.from_numpy(codec.encode_chunk(chunks))  # (N, C, A)
    network = FlowPolicyConfig(
        observation_dim=obs_tensor.shape[1],
        action_dim=chunk_tensor.shape[2],
        chunk_size=config.chunk_size,
        feature_dim=config.feature_dim,
        encoder_hidden=config.encoder_hidden,
        head_hidden=config.head_hidden,
        flow_steps=config.flow_steps,
    )
    net = FlowPolicyNet(network)
    fit = _fit(net, obs_tensor, chunk_tensor, config, on_progress, should_stop)
    policy_config = BasePolicyConfig(
        task=spec.name,
        action_names=spec.action_names(),
        action_low=[c.low for c in spec.actions],
        action_high=[c.high for c in spec.actions],
        control_hz=float(demos.meta.get("control_hz", spec.control_hz)),
        execute_steps=config.execute_steps,
        policy_input_dim=demos.episodes[0].policy_input.shape[1],
        proprio_dim=demos.episodes[0].proprio.shape[1],
        use_proprio=config.use_proprio,
        input_indices=keep,
        input_names=[names[i] for i in keep],
        relative_axes=relative_axes,
        observation_layout=demos.meta.get("policy_input_layout", demos.meta.get("layout")),
        observation_mean=codec.observation_mean.tolist(),
        observation_std=codec.observation_std.tolist(),
        observation_fine_gain=codec.fine_gain,
        action_scale=codec.action_scale.tolist(),
        action_mean=codec.action_mean.tolist(),
        action_std=codec.action_std.tolist(),
        network=network,
        training={
            "recipe": config.model_dump(),
            "demos": str(demos.folder),
            "demo_episodes": len(demos.episodes),
            "demo_steps": demos.steps,
            "demo_seeds": demos.meta.get("seeds"),
            "demo_brick_size": demos.meta.get("brick_size"),
            "demo_brick_widths": demos.meta.get("brick_widths"),
            # How the demonstrations were made (their meta.json's settings), so that the base
            # can be reproduced from the checkpoint alone.
            "demonstrator": demos.meta.get("demonstrator"),
            "demo_seed_ranges": demos.meta.get("seed_ranges"),
            "steps": fit.steps,
            "total_steps": fit.total_steps,
            "stopped_early": fit.stopped_early,
            "final_flow_loss": fit.loss,
            "train_seconds": round(fit.seconds, 1),
        },
    )
    return net, policy_config


@dataclass
class FitResult:
    loss: float  # mean flow loss of the last logged window
    steps: int  # gradient steps done
    total_steps: int  # gradient steps the epochs asked for
    seconds: float
    stopped_early: str | None  # None, "max_minutes" or "interrupted"


def _fit(
    net: FlowPolicyNet,
    observations: torch.Tensor,
    chunks: torch.Tensor,
    config: BaseTrainConfig,
    on_progress: Callable[[TrainProgress], None] | None,
    should_stop: Callable[[], bool] | None = None,
) -> FitResult:
    """Minibatch AdamW on the flow loss, until the epochs are done or it is stopped early."""
    count = observations.shape[0]
    total_steps = max(1, int(config.epochs * count / config.batch_size))
    optimizer = torch.optim.AdamW(
        net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    scheduler = _schedule(optimizer, total_steps)
    generator = torch.Generator().manual_seed(config.seed)
    net.train()
    window: list[float] = []
    start, recent, step = time.perf_counter(), float("nan"), 0
    stopped: str | None = None
    order = torch.randperm(count, generator=generator)
    cursor = 0
    for step in range(1, total_steps + 1):
        if cursor + config.batch_size > count:
            order, cursor = torch.randperm(count, generator=generator), 0
        batch = order[cursor : cursor + config.batch_size]
        cursor += config.batch_size
        loss, _ = net.flow_loss(observations[batch], chunks[batch], generator=generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        optimizer.step()
        scheduler.step()
        window.append(float(loss.detach()))
        elapsed = time.perf_counter() - start
        if step < total_steps and should_stop is not None and should_stop():
            stopped = "interrupted"
        elif step < total_steps and config.max_minutes is not None:
            stopped = "max_minutes" if elapsed > 60.0 * config.max_minutes else None
        if step % 50 == 0 or step == total_steps or stopped is not None:
            recent, window = float(np.mean(window)), []
            if on_progress is not None:
                on_progress(TrainProgress(step, total_steps, recent, elapsed))
        if stopped is not None:
            break
    net.eval()
    recent = float(np.mean(window)) if window else recent
    return FitResult(recent, step, total_steps, time.perf_counter() - start, stopped)
