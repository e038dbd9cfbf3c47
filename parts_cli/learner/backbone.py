"""EXPO-FT's backbone updates: the base policy itself fine-tuned online toward the edit policy.

The paper's EXPO-FT baseline (Sec. IV-B; Dong et al., 2026) learns an edit policy that
modifies the VLA's chunks under Q-guidance *while continuing to update the VLA*. Here the edit
policy is the full-task residual (TD3+BC on the terminal progress reward, as `full-task`), and
after every episode the base policy's whole network (encoder and flow head) takes
`updates_per_attempt` steps of its own conditional flow-matching loss toward the chunks the
edit policy makes of its nominal ones, on every state the run has recorded: the base absorbs the
edits, as EXPO's base policy is trained by behaviour cloning on the actions its edits produce.

    each base query in an episode   QueryLog keeps the network input o (O') and the pose offset
    after the episode's record      backbone/<contract>/attempt_<id>.npz {inputs, offsets,
                                    states, nominal}
    each backbone update            a minibatch of recorded queries; target = encode(a-bar +
                                    B * M * actor(s, a-bar) - offset), the edit policy's current
                                    edit without its exploration noise; one AdamW step
    every checkpoint                checkpoints/<label>/base_policy/ (a base-policy checkpoint
                                    that `parts eval` deploys) + the optimiser's state

The targets leave the exploration noise out: a base trained on the noisy executed chunks fell
from progress 0.75 to 0.15 in two episodes on lego_sort (it learns the noise), where EXPO's own
choice among edited samples by Q keeps noise out of what its base imitates.

EXPO's on-the-fly choice is modelled too (`parts_cli.policy.edit_choice.EditChoice`): at each
base query K samples of the base (K distinct initial noises; `candidates` in baseline.json, 8),
each edited by the edit policy, and the one of the highest min_j Q_j(s, A-bar, U) runs, with the
runtime's exploration noise added to its edit in training. The critic sees the nominal chunk
(`ResidualDims.critic_sees_nominal`, EXPO-FT's only): the TD target takes the next query's
chosen chunk (next_nominal), the actor loss Q(s, A-bar, f(s, A-bar)). The chosen chunk is what
the query log, the replay and so the base's targets hold; `parts eval` deploys the choice with
the checkpoint's critic. A run made before it (no `candidates`, a critic of U alone) is refused
by `parts train --resume` (exit 2) and evaluated as it was trained, without the choice.
The backbone file of an attempt is written, atomically, before the attempt's replay file under
the id that file will get, so every recorded attempt has its backbone data (a kill between the
two leaves a file the next attempt overwrites). The residual's state (z, p) keeps the z of the
encoder that produced it: an updated encoder moves the states under the critic, which is part
of what this baseline measures.
"""

from __future__ import annotations

import dataclasses
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from parts_cli.backends.protocol import Observation
from parts_cli.catalogue import TaskSpec
from parts_cli.checkpoints import current_checkpoint, flatten_optimisers, unflatten_optimiser
from parts_cli.errors import InputError, damaged_file
from parts_cli.policy.base import FlowBasePolicy, load_base_policy, write_checkpoint_files
from parts_cli.policy.base_data import action_offset
from parts_cli.policy.edit_choice import EditChoice
from parts_cli.policy.protocol import BaseChunk, BasePolicy
from parts_cli.policy.residual import ResidualActor
from parts_cli.replay import AttemptRecord, ReplayStore, attempt_files, attempt_id_of
from parts_cli.rollout.composition import ActionLayout, action_layout, compose_command
from parts_cli.runs import NPZ_READ_ERRORS
from parts_cli.writes import strict_json, write_atomic

if TYPE_CHECKING:
    from parts_cli.learner.online import OnlineTrainer

BACKBONE_DIR = "backbone"  # runs/NAME/backbone/<contract>/attempt_<id>.npz
TUNED_BASE = "base_policy"  # checkpoints/<label>/base_policy/: the fine-tuned base policy
BACKBONE_OPTIM = "backbone_optim.safetensors"
BACKBONE_STATE = "backbone.json"


@dataclass(frozen=True)
class BackboneSettings:
    """How the base policy is fine-tuned (recorded in the run's baseline.json)."""

    updates_per_attempt: int = 200
    batch_size: int = 64
    learning_rate: float = 3e-5  # a thirtieth of the base's own training peak (1e-3)
    max_grad_norm: float = 1.0

    def to_json(self) -> dict[str, float]:
        return dataclasses.asdict(self)


FIELDS = ("inputs", "offsets", "states", "nominal")  # the arrays of a backbone file


@dataclass
class _Query:
    inputs: np.ndarray  # (O',) the normalised network input
    offset: np.ndarray  # (A,) what the base subtracts to make its chunk relative to the pose
    actions: np.ndarray  # (C, A) the chunk the base returned


class QueryLog:
    """A `BasePolicy` that passes every query to `source` (default `policy`; EXPO's choice among
    `policy`'s samples) and keeps what `policy` needs to train on: the chunk that was answered."""

    def __init__(self, policy: FlowBasePolicy, source: BasePolicy | None = None) -> None:
        self.policy = policy
        self.source: BasePolicy = source if source is not None else policy
        self.queries: list[_Query] = []

    def __getattr__(self, name: str) -> Any:  # chunk_size, execute_steps, reseed, ...
        return getattr(self.__dict__["source"], name)

    def reset(self) -> None:
        self.queries.clear()
        self.source.reset()

    def infer(self, obs: Observation, noise: np.ndarray | None = None) -> BaseChunk:
        chunk = self.source.infer(obs, noise=noise)
        axes, dim = self.policy.config.relative_axes, self.policy.action_dim
        offset = action_offset(np.asarray(obs.proprio, dtype=np.float32), axes, dim)
        self.queries.append(_Query(self.policy.network_input(obs), offset, chunk.actions))
        return chunk

    def matching(self, record: AttemptRecord) -> list[_Query] | None:
        """The queries whose chunks are the record's nominal chunks, in order (None: not found)."""
        n = record.transitions
        for start in range(len(self.queries) - n, -1, -1):  # the attempt's are the latest
            window = self.queries[start : start + n]
            if all(np.array_equal(q.actions, record.nominal[i]) for i, q in enumerate(window)):
                return window
        return None


def backbone_arrays(record: AttemptRecord, queries: list[_Query]) -> dict[str, np.ndarray]:
    return {
        "inputs": np.stack([query.inputs for query in queries]).astype(np.float32),
        "offsets": np.stack([query.offset for query in queries]).astype(np.float32),
        "states": record.states.astype(np.float32),
        "nominal": record.nominal.astype(np.float32),
    }


def write_backbone_file(folder: Path, attempt_id: int, arrays: dict[str, np.ndarray]) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)  # type: ignore[arg-type]
    write_atomic(folder / f"attempt_{attempt_id:06d}.npz", buffer.getvalue())


def read_backbone_file(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: np.array(data[name], dtype=np.float32) for name in FIELDS}
    except NPZ_READ_ERRORS as error:
        raise damaged_file(path, error, "a damaged backbone file", _HINT) from None
    ranks = {"inputs": 2, "offsets": 2, "states": 2, "nominal": 3}
    ranked = all(arrays[name].ndim == rank for name, rank in ranks.items())
    if not ranked or len({len(array) for array in arrays.values()}) != 1:
        shapes = ValueError(", ".join(f"{k} {v.shape}" for k, v in arrays.items()))
        raise damaged_file(
            path, shapes, "a damaged backbone file (its arrays do not pair up)", _HINT
        )
    return arrays


_HINT = "restore it from a backup, or move it aside"


@dataclass
class BackboneTuner:
    """The base policy's network, its optimiser, the edit policy it learns from and the run's
    recorded queries."""

    policy: FlowBasePolicy
    actor: ResidualActor  # the edit policy: U = actor(s, a-bar)
    layout: ActionLayout
    settings: BackboneSettings
    seed: int
    phase: int = 1  # the run's online phase: a resumed one draws other minibatches and noise
    recorded: list[dict[str, np.ndarray]] = field(default_factory=list)
    updates: int = 0

    def __post_init__(self) -> None:
        self.net = self.policy.net
        self.optimiser = torch.optim.AdamW(
            self.net.parameters(), lr=self.settings.learning_rate, weight_decay=0.0
        )
        self.generator = torch.Generator().manual_seed(
            self.seed * 7907 + 11 + 104_729 * (self.phase - 1)
        )
        self._tensors: dict[str, torch.Tensor] | None = None

    @property
    def pairs(self) -> int:
        return sum(len(arrays["inputs"]) for arrays in self.recorded)

    def add(self, arrays: dict[str, np.ndarray], source: Path | None = None) -> None:
        """One attempt's queries (non-finite ones are left out); widths that are not this
        policy's and this actor's are a damaged file, named by `source`."""
        widths = {
            "inputs": (self.net.config.observation_dim,),
            "offsets": (self.policy.action_dim,),
            "states": (self.actor.dims.state_dim,),
            "nominal": (self.policy.chunk_size, self.policy.action_dim),
        }
        wrong = [name for name, shape in widths.items() if arrays[name].shape[1:] != shape]
        if wrong:
            found = ", ".join(
                f"{name} {arrays[name].shape[1:]}, not {widths[name]}" for name in wrong
            )
            raise damaged_file(
                source or "a backbone file",
                ValueError(found),
                "a backbone file of another base policy or residual",
                _HINT,
            )
        if all(np.isfinite(array).all() for array in arrays.values()):
            self.recorded.append(arrays)
            self._tensors = None

    def targets(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The normalised flow targets (B, C, A): the edit policy's chunk, relative to the pose."""
        with torch.no_grad():
            edit = self.actor(batch["states"], batch["nominal"]).numpy()  # (B, C, d) in [-1, 1]
        edited = compose_command(batch["nominal"].numpy(), edit, self.layout)
        relative = edited - batch["offsets"].numpy()[:, None, :]
        return torch.from_numpy(self.policy.codec.encode_chunk(relative))

    def learn(self) -> dict[str, float]:
        """`updates_per_attempt` flow-matching steps on minibatches of every recorded query."""
        if not self.recorded:
            return {}
        if self._tensors is None:
            self._tensors = {
                name: torch.from_numpy(np.concatenate([arrays[name] for arrays in self.recorded]))
                for name in FIELDS
            }
        data, settings, loss_value = self._tensors, self.settings, 0.0
        count = len(data["inputs"])
        for _ in range(settings.updates_per_attempt):
            rows = torch.randint(0, count, (settings.batch_size,), generator=self.generator)
            batch = {name: tensor[rows] for name, tensor in data.items()}
            loss, _ = self.net.flow_loss(batch["inputs"], self.targets(batch), self.generator)
            self.optimiser.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), settings.max_grad_norm)
            self.optimiser.step()
            loss_value = float(loss.detach())
        self.updates += settings.updates_per_attempt
        return {"backbone_flow_loss": loss_value}

    def save_into(self, checkpoint: Path) -> None:
        """The fine-tuned base policy and the optimiser, inside a checkpoint being written."""
        folder = checkpoint / TUNED_BASE
        folder.mkdir(parents=True, exist_ok=True)
        config = self.policy.config
        training = {**config.training, "fine_tuned": {"updates": self.updates, "pairs": self.pairs}}
        write_checkpoint_files(config.model_copy(update={"training": training}), self.net, folder)
        tensors, groups = flatten_optimisers({"backbone": self.optimiser})
        save_file(tensors, str(checkpoint / BACKBONE_OPTIM))
        state = {"updates": self.updates, "param_groups": groups}
        path = checkpoint / BACKBONE_STATE
        path.write_text(strict_json(state, str(path)) + "\n")

    def load_from(self, checkpoint: Path, spec: TaskSpec | None = None) -> None:
        """The weights and optimiser a checkpoint's `save_into` wrote."""
        tuned = tuned_base_policy(checkpoint, spec, self.seed, required=True)
        assert tuned is not None  # required: its absence is raised
        folder = checkpoint / TUNED_BASE
        try:
            self.net.load_state_dict(tuned.net.state_dict())
        except RuntimeError as error:  # another architecture than the run's base
            raise damaged_file(folder, error, "a fine-tuned base of another shape", _HINT) from None
        try:
            tensors = load_file(str(checkpoint / BACKBONE_OPTIM))
            state = json.loads((checkpoint / BACKBONE_STATE).read_text())
            optimiser = unflatten_optimiser("backbone", tensors, state["param_groups"])
            self.optimiser.load_state_dict(optimiser)
            self.updates = int(state["updates"])
        except (OSError, SafetensorError, ValueError, KeyError, TypeError, RuntimeError) as error:
            raise damaged_file(checkpoint, error, "a damaged backbone optimiser", _HINT) from None


def tunable_policy(policy: object) -> FlowBasePolicy:
    """The in-process flow base policy EXPO-FT fine-tunes; a served one cannot be."""
    if not isinstance(policy, FlowBasePolicy):
        raise InputError(
            "--baseline expo-ft: the base policy must be a local flow-matching checkpoint "
            f"(its weights are updated), not {type(policy).__name__}"
        )
    return policy


def load_backbone_data(
    run_dir: Path, contract: str, ids: set[int]
) -> list[tuple[Path, dict[str, np.ndarray]]]:
    """The recorded queries of the replay's attempts `ids`, in id order, with their files."""
    folder = run_dir / BACKBONE_DIR / contract
    if not folder.is_dir():
        return []
    return [
        (path, read_backbone_file(path))
        for path in attempt_files(folder)
        if attempt_id_of(path) in ids
    ]


class BackboneStore:
    """A replay store that writes each attempt's backbone pairs just before the attempt."""

    def __init__(self, store: ReplayStore, log: QueryLog, tuner: BackboneTuner) -> None:
        self.store, self.log, self.tuner = store, log, tuner
        self.folder = store.directory.parent.parent / BACKBONE_DIR / store.directory.name
        self.unmatched = 0  # attempts whose queries were not all logged (none expected)

    def write(self, record: AttemptRecord) -> int:
        queries = self.log.matching(record)
        if queries is None:
            self.unmatched += 1
            # a file a kill left under this id (before its replay file) is not this attempt's
            (self.folder / f"attempt_{self.store.next_id:06d}.npz").unlink(missing_ok=True)
        else:
            arrays = backbone_arrays(record, queries)
            write_backbone_file(self.folder, self.store.next_id, arrays)
            self.tuner.add(arrays)
        return self.store.write(record)

    def load(self) -> list[AttemptRecord]:
        return self.store.load()

    def __len__(self) -> int:
        return len(self.store)


def attach_backbone(
    trainer: OnlineTrainer, settings: BackboneSettings, candidates: int
) -> BackboneTuner:
    """Make `trainer` fine-tune its session's base policy toward its one residual's edits
    (EXPO-FT): the base as of the run's current checkpoint, every recorded attempt's queries,
    and the hooks that learn after each attempt and save with each checkpoint. Each query runs
    the best of `candidates` samples of the base by the critic (`EditChoice`)."""
    session = trainer.session
    (name,) = trainer.contracts  # a baseline run has its one whole-episode contract
    store = trainer.stores[name]
    if not isinstance(store, ReplayStore):
        raise TypeError(f"{name}: attach the backbone before wrapping the replay store")
    policy = tunable_policy(session.base_policy)
    layout = action_layout(trainer.contracts[name], session.spec)
    actor, critic = trainer.networks[name].actor, trainer.networks[name].critic
    if not trainer.dims[name].critic_sees_nominal:
        raise InputError(
            f"{trainer.run_dir}: an EXPO-FT run whose critic does not see the nominal chunk "
            "(made before EXPO's choice among the base's samples by Q); start a new run"
        )
    tuner = BackboneTuner(policy, actor, layout, settings, trainer.config.seed, trainer.phase_id)
    current = current_checkpoint(trainer.run_dir)
    if current is not None:  # every checkpoint of the run holds the base as it was then
        tuner.load_from(current, session.spec)
    ids = {attempt_id_of(path) for path in attempt_files(store.directory)}
    for path, arrays in load_backbone_data(trainer.run_dir, name, ids):
        tuner.add(arrays, path)
    choice = EditChoice(policy, actor, critic, candidates, trainer.config.seed)
    log = QueryLog(policy, choice)  # the chosen chunk is what the run records and tunes toward
    trainer.session = dataclasses.replace(session, base_policy=log)
    recording = BackboneStore(store, log, tuner)
    trainer.stores[name] = recording  # type: ignore[assignment]

    def learn(contract: str) -> dict[str, float]:
        info = tuner.learn()
        if recording.unmatched:  # in metrics.jsonl: attempts the base was not trained on
            info["backbone_unmatched"] = float(recording.unmatched)
        return info

    trainer.learn_hooks.append(learn)
    trainer.checkpoint_hooks.append(tuner.save_into)
    return tuner


def tuned_base_policy(
    checkpoint: Path, spec: TaskSpec | None, seed: int, required: bool = False
) -> FlowBasePolicy | None:
    """The fine-tuned base policy a checkpoint holds (EXPO-FT's), or None; `required` (an
    EXPO-FT run's checkpoint): its absence is a damaged checkpoint, not the untuned base."""
    folder = checkpoint / TUNED_BASE
    if folder.is_dir():
        return load_base_policy(folder, spec, seed=seed)
    if required:
        raise _missing_tuned_base(checkpoint)
    return None


def _missing_tuned_base(checkpoint: Path) -> InputError:
    return damaged_file(
        checkpoint,
        FileNotFoundError(f"no {TUNED_BASE}/"),
        "an EXPO-FT checkpoint without its fine-tuned base policy",
        _HINT,
    )
