"""The learned base policy pi_0: a chunked flow-matching policy, and its checkpoint.

    query at t: o_t --> z, chunk A-bar_t (C actions) = denormalise(flow(noise | z)) + pose_t
    the runtime executes the first E of them, then queries again at t + E

A checkpoint is a folder with `config.json` (task, action names, C, E, control rate,
observation layout, normalisation statistics, network sizes, how it was trained) and
`weights.safetensors`; loading never unpickles anything. `load_base_policy()` with no
path loads the checkpoint shipped for the task (`parts_cli/assets/base_policy/` for lego_sort,
`parts_cli/assets/base_policy_cable_insert/` for cable_insert). lego_sort's base also ships the
demonstrations it was trained on (`parts_cli/assets/base_policy_demos/`), so that
`parts base train --demos bundled` rebuilds it.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError, Problem
from parts_cli.policy.base_data import ChunkCodec, action_offset, observation_vector
from parts_cli.policy.base_model import FlowPolicyConfig, FlowPolicyNet
from parts_cli.policy.protocol import BaseChunk
from parts_cli.runs import read_run_model
from parts_cli.writes import replace_folder, settle_folder, staging_folder

ASSETS = Path(__file__).resolve().parent.parent / "assets"
SHIPPED_CHECKPOINT = ASSETS / "base_policy"  # lego_sort's
SHIPPED_CHECKPOINTS = {
    "lego_sort": SHIPPED_CHECKPOINT,
    "cable_insert": ASSETS / "base_policy_cable_insert",
}
# The demonstrations a shipped checkpoint was trained on, where they ship beside it.
BUNDLED_DEMOS = {"lego_sort": ASSETS / "base_policy_demos"}
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "weights.safetensors"
FORMAT = "parts.base_policy.v1"
CHECKPOINT_HINT = "copy the checkpoint folder again, or retrain it with `parts base train`"


class BasePolicyConfig(BaseModel):
    """Everything needed to run a base-policy checkpoint, besides its weights."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    format: str = Field(default=FORMAT, description="Checkpoint format tag.")
    task: str = Field(description="Task the policy was trained for, e.g. `lego_sort`.")
    action_names: list[str] = Field(description="Action coordinates, in `TaskSpec.actions` order.")
    action_low: list[float] = Field(
        description="Lowest commandable value per coordinate (chunks are clipped)."
    )
    action_high: list[float] = Field(description="Highest commandable value per coordinate.")
    control_hz: float = Field(
        gt=0, le=1000, description="Control rate the demonstrations were recorded at."
    )
    execute_steps: int = Field(
        ge=1, description="E: actions executed from each chunk before re-querying."
    )
    policy_input_dim: int = Field(description="O: length of `Observation.policy_input`.")
    proprio_dim: int = Field(description="P: length of `Observation.proprio`.")
    input_indices: list[int] = Field(
        description="Entries of [policy_input (, proprio)] the network reads, in order."
    )
    input_names: list[str] = Field(default_factory=list, description="Their names.")
    use_proprio: bool = Field(
        description="Whether proprio is appended to `policy_input` as network input."
    )
    relative_axes: list[tuple[int, int]] = Field(
        description="(action index, proprio index) pairs whose chunk is relative to the current pose."
    )
    observation_layout: Any = Field(
        default=None, description="The demonstrations' `policy_input` layout."
    )
    observation_mean: list[float] = Field(description="Per-coordinate mean of the network input.")
    observation_std: list[float] = Field(description="Per-coordinate std of the network input.")
    observation_fine_gain: float = Field(
        default=0.0, description="Gain of the symlog fine channel of the input (0: none)."
    )
    action_scale: list[float] = Field(
        description="Per-coordinate symlog scale of the relative chunk (0: linear)."
    )
    action_mean: list[float] = Field(description="Per-coordinate mean of the compressed chunk.")
    action_std: list[float] = Field(description="Per-coordinate std of the compressed chunk.")
    noise_scale: float = Field(
        default=1.0,
        ge=0.0,
        description="Std of the initial noise drawn when `infer` gets none (1: the trained N(0, I)).",
    )
    network: FlowPolicyConfig = Field(description="Network sizes, C and the Euler steps K.")
    training: dict[str, Any] = Field(
        default_factory=dict, description="How the checkpoint was made."
    )

    @field_validator("format")
    @classmethod
    def _known_format(cls, value: str) -> str:
        if value != FORMAT:
            raise ValueError(f"{value!r} is not {FORMAT!r}, the only checkpoint format parts reads")
        return value

    @model_validator(mode="after")
    def _sizes_agree(self) -> BasePolicyConfig:
        """A damaged config is refused as it loads, not at the first query (or silently
        broadcast: a one-value `action_low` would floor every coordinate)."""
        actions = self.network.action_dim
        per_action = ("action_names", "action_low", "action_high", "action_scale",
                      "action_mean", "action_std")  # fmt: skip
        for name in per_action:
            if len(getattr(self, name)) != actions:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries, not {actions}")
        read = len(self.input_indices)
        if not len(self.observation_mean) == len(self.observation_std) == read:
            raise ValueError(
                f"observation_mean and observation_std must have one entry per input ({read})"
            )
        channels = 2 if self.observation_fine_gain > 0 else 1  # the symlog fine channel doubles
        if self.network.observation_dim != read * channels:
            raise ValueError(
                f"the network reads {self.network.observation_dim} inputs, the config gives "
                f"{read * channels}"
            )
        inputs = self.policy_input_dim + (self.proprio_dim if self.use_proprio else 0)
        if any(not 0 <= index < inputs for index in self.input_indices):
            raise ValueError(f"input_indices must lie in 0..{inputs - 1}")
        if any(not (0 <= a < actions and 0 <= p < self.proprio_dim) for a, p in self.relative_axes):
            raise ValueError("relative_axes pair an action and a proprio entry that do not exist")
        if any(low > high for low, high in zip(self.action_low, self.action_high, strict=True)):
            raise ValueError("an action_low is above its action_high")
        if self.execute_steps > self.network.chunk_size:
            raise ValueError(
                f"execute_steps E={self.execute_steps} exceeds the chunk size C="
                f"{self.network.chunk_size}"
            )
        return self


def codec_of(config: BasePolicyConfig) -> ChunkCodec:
    """The checkpoint's normalisation, as the codec training used."""

    def array(values: list[float]) -> np.ndarray:
        return np.asarray(values, dtype=np.float32)

    return ChunkCodec(
        array(config.observation_mean), array(config.observation_std), config.observation_fine_gain,
        array(config.action_scale), array(config.action_mean), array(config.action_std),
    )  # fmt: skip


class FlowBasePolicy:
    """A `BasePolicy`: chunks from a flow-matching head, features from its encoder."""

    def __init__(self, config: BasePolicyConfig, net: FlowPolicyNet, seed: int = 0) -> None:
        self.config = config
        self.net = net.eval()
        self.chunk_size = config.network.chunk_size  # C
        self.execute_steps = config.execute_steps  # E
        self.feature_dim = config.network.feature_dim  # Z
        self.action_dim = config.network.action_dim  # A
        self.codec = codec_of(config)
        self.noise_scale = float(config.noise_scale)
        self._low = np.asarray(config.action_low, dtype=np.float32)
        self._high = np.asarray(config.action_high, dtype=np.float32)
        self._seed = seed
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Start of an episode: the policy is memoryless, nothing to clear."""

    def reseed(self, seed: int) -> None:
        """Reseed the initial noise drawn when `infer` gets no `noise`."""
        self._seed = seed
        self._rng = np.random.default_rng(seed)

    def network_input(self, obs: Observation) -> np.ndarray:
        """The normalised network input (O',) for `obs`, as `infer` feeds it to the encoder."""
        if obs.policy_input is None:
            raise InputError("the observation carries no `policy_input` for the base policy")
        if obs.policy_input.shape != (self.config.policy_input_dim,) or obs.proprio.shape != (
            self.config.proprio_dim,
        ):
            raise InputError(
                f"observation sizes policy_input {obs.policy_input.shape}, proprio {obs.proprio.shape} do not match "
                f"the base policy's ({self.config.policy_input_dim},), ({self.config.proprio_dim},)"
            )
        raw = observation_vector(
            obs.policy_input, obs.proprio, self.config.use_proprio, self.config.input_indices
        )
        return self.codec.encode_observation(raw)

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        """The nominal chunk (C, A) and features z (Z,) for `obs`; `noise` (C, A) is x_0."""
        start = time.perf_counter()
        if obs.policy_input is None:
            raise InputError("the observation carries no `policy_input` for the base policy")
        shape = (self.chunk_size, self.action_dim)
        if noise is None:
            noise = self.noise_scale * self._rng.standard_normal(shape).astype(np.float32)
        elif noise.shape != shape:
            raise InputError(f"noise has shape {noise.shape}, the policy expects {shape}")
        observation = torch.from_numpy(self.network_input(obs))[None]
        with torch.inference_mode():
            chunk, features = self.net.sample(
                observation, torch.as_tensor(noise, dtype=torch.float32)[None]
            )
        actions = self.codec.decode_chunk(chunk[0].numpy())  # (C, A) relative
        actions = (
            actions
            + action_offset(obs.proprio, self.config.relative_axes, self.action_dim)[None, :]
        )
        actions = np.clip(actions, self._low, self._high).astype(np.float32)
        elapsed_ms = (time.perf_counter() - start) * 1000.0
        return BaseChunk(
            actions=actions, features=features[0].numpy().astype(np.float32), infer_ms=elapsed_ms
        )


def check_checkpoint_out(out: Path, *, overwrite: bool) -> None:
    """Refuse an `out` whose replacing would lose something, before any training: a non-empty
    folder that is not a base-policy checkpoint (always), or a checkpoint unless `overwrite`."""
    existing = settle_folder(out)  # the old checkpoint too, where a kill left it aside
    if not existing.is_dir() or not any(existing.iterdir()):
        return  # nothing there (a file where the folder goes is `check_output`'s refusal)
    names = sorted(path.name for path in existing.iterdir())
    if set(names) != {CONFIG_FILE, WEIGHTS_FILE}:
        shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
        raise InputError(
            f"{out}: exists and is not a base-policy checkpoint (it holds {shown}); "
            "choose another --out"
        )
    if not overwrite:
        raise InputError(
            f"{out}: holds a base-policy checkpoint (choose another --out, or pass --overwrite "
            "to replace it)"
        )


def save_checkpoint(config: BasePolicyConfig, net: FlowPolicyNet, out: Path) -> Path:
    """Write `out/` (config.json + weights.safetensors) atomically: a kill -9 at any point leaves
    the old checkpoint or the new one (see `parts_cli.writes.replace_folder`). Only an empty
    folder or an old checkpoint is replaced; any other folder is an `InputError`."""
    check_checkpoint_out(out, overwrite=True)
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = staging_folder(out)  # also removes those a killed training left
    try:
        write_checkpoint_files(config, net, staging)
        staging.chmod(0o755)  # mkdtemp makes it private; a checkpoint is meant to be shared
        for path in staging.iterdir():
            path.chmod(0o644)
        replace_folder(staging, out)  # fsyncs both files before any rename
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return out


def write_checkpoint_files(config: BasePolicyConfig, net: FlowPolicyNet, folder: Path) -> None:
    """config.json and weights.safetensors into `folder` (the caller makes the folder atomic)."""
    tensors = {
        name: tensor.detach().contiguous().cpu() for name, tensor in net.state_dict().items()
    }
    save_file(tensors, str(folder / WEIGHTS_FILE), metadata={"format": FORMAT})
    (folder / CONFIG_FILE).write_text(config.model_dump_json(indent=2) + "\n")


def read_config(path: Path) -> BasePolicyConfig:
    """The checkpoint's config; a missing or malformed one is an `InputError`."""
    path = settle_folder(path)
    config_path = path / CONFIG_FILE
    if not config_path.is_file() or not (path / WEIGHTS_FILE).is_file():
        raise InputError(
            f"{path}: not a base-policy checkpoint",
            [
                Problem(
                    what=f"expected {CONFIG_FILE} and {WEIGHTS_FILE}",
                    where=str(path),
                    hint="train one with `parts base train --demos DIR --out PATH`",
                )
            ],
        )
    return read_run_model(
        config_path, BasePolicyConfig, "the base policy's configuration", CHECKPOINT_HINT
    )


def check_action_space(config: BasePolicyConfig, spec: TaskSpec, where: str) -> None:
    """A checkpoint of another task, or whose action coordinates differ from the task's, is bad
    input (two tasks with the same arm share their action names, not their observations)."""
    if config.task != spec.name:
        raise InputError(
            f"base policy {where} was trained for task {config.task!r}, not {spec.name!r}",
            [
                Problem(
                    what=f"checkpoint task {config.task!r}",
                    where=where,
                    field="task",
                    hint=f"train one for {spec.name!r} with `parts base train --task {spec.name}`",
                )
            ],
        )
    expected = spec.action_names()
    if config.action_names != expected:
        raise InputError(
            f"base policy {where} does not match task {spec.name!r}'s action space",
            [
                Problem(
                    what=f"policy actions {config.action_names}",
                    where=where,
                    field="action_names",
                    hint=f"task {spec.name!r} has {expected}",
                )
            ],
        )
    if abs(config.control_hz - spec.control_hz) > 1e-9:  # its C and E count steps of that rate
        raise InputError(
            f"base policy {where} runs at {config.control_hz:g} Hz, task {spec.name!r} at "
            f"{spec.control_hz:g} Hz",
            [Problem(what=f"control_hz {config.control_hz:g}", where=where, field="control_hz")],
        )


def shipped_checkpoint(spec: TaskSpec | None) -> Path:
    """The checkpoint shipped for `spec`'s task (lego_sort's without a spec)."""
    task = "lego_sort" if spec is None else spec.name
    if task not in SHIPPED_CHECKPOINTS:
        raise InputError(f"no base policy is shipped for task {task!r}: pass a checkpoint")
    return SHIPPED_CHECKPOINTS[task]


def bundled_demos(task: str) -> Path:
    """The demonstrations `task`'s shipped base policy was trained on."""
    if task not in BUNDLED_DEMOS:
        raise InputError(
            f"--demos bundled: no demonstrations ship for task {task!r}",
            [
                Problem(
                    what=f"bundled demonstrations exist for {', '.join(BUNDLED_DEMOS)}",
                    where="--demos",
                    hint=f"record them with `parts base demos --task {task} --out DIR`",
                )
            ],
        )
    return BUNDLED_DEMOS[task]


def weights_digest(path: Path) -> str:
    """sha256 of a checkpoint's weights file (hex): the same digest, the same network."""
    return hashlib.sha256((path / WEIGHTS_FILE).read_bytes()).hexdigest()


def load_base_policy(
    path: Path | None = None, spec: TaskSpec | None = None, seed: int = 0
) -> FlowBasePolicy:
    """Load a checkpoint folder (default: the one shipped for `spec`'s task), checked against
    `spec` if given."""
    path = settle_folder(Path(path)) if path is not None else shipped_checkpoint(spec)
    config = read_config(path)
    if spec is not None:
        check_action_space(config, spec, str(path))
    net = FlowPolicyNet(config.network)
    weights = path / WEIGHTS_FILE
    try:
        with weights.open("rb"):  # safetensors reports an unreadable file as a missing one
            pass
    except OSError as error:
        raise InputError(f"{weights}: cannot read the weights ({error.strerror})") from None
    try:
        state = load_file(str(weights))
        net.load_state_dict(state)
    except (RuntimeError, OSError, SafetensorError) as error:
        raise InputError(
            f"{path}: weights are damaged or do not fit the config",
            [Problem(what=str(error)[:300], where=str(path))],
        ) from None
    return FlowBasePolicy(config, net, seed=seed)
