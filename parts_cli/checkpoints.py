"""Checkpoints: state dicts (safetensors) plus JSON config, never pickled objects.

    checkpoints/ckpt_000040/<contract>/actor.safetensors      the residual actor (eval needs only this)
                                        critic.safetensors     twin critics
                                        actor_target.safetensors, critic_target.safetensors
                                        optim.safetensors      Adam moments and step counts
                                        optim.json             Adam's hyper-parameters, per optimiser
                                        config.json            ResidualDims, learner config, counters
    checkpoints/current                 text: the name of the latest complete checkpoint

A checkpoint is built in a temporary folder and renamed into place, then `current` is
swapped atomically, so a kill -9 at any moment leaves the previous checkpoint current.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from parts_cli.contract.models import Contract
from parts_cli.contract.models import Learner as LearnerConfig
from parts_cli.errors import InputError, Problem, damaged_file
from parts_cli.learner.networks import make_networks
from parts_cli.learner.td3bc import Networks
from parts_cli.policy.residual import ResidualActor, ResidualDims, TwinCritic
from parts_cli.writes import fault_pause, fsync_tree, write_atomic, write_json

T = TypeVar("T")
_MODULES = ("actor", "critic", "actor_target", "critic_target")


def save_checkpoint(
    run_dir: Path,
    label: str,
    networks: dict[str, Networks],
    dims: dict[str, ResidualDims],
    info: dict[str, Any],
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write every bottleneck's networks under checkpoints/<label>/ and make it current; the
    folder written (`<label>.2`, `.3` ... where `<label>` exists: nothing saved is replaced).
    `extra(folder)` writes more into the folder before it is made durable and renamed (EXPO-FT:
    the fine-tuned base policy)."""
    root = run_dir / "checkpoints"
    label = free_label(run_dir, label)
    final = root / label
    temp = root / f".tmp-{label}-{os.getpid()}"
    shutil.rmtree(temp, ignore_errors=True)
    for name, nets in networks.items():
        folder = temp / name
        folder.mkdir(parents=True)
        for module in _MODULES:
            state = {
                key: value.contiguous() for key, value in getattr(nets, module).state_dict().items()
            }
            save_file(state, str(folder / f"{module}.safetensors"))
        tensors, groups = flatten_optimisers(
            {"actor": nets.actor_optim, "critic": nets.critic_optim}
        )
        save_file(tensors, str(folder / OPTIM_TENSORS))
        write_json(folder / OPTIM_GROUPS, groups)
        config = {"contract": name, "dims": dims[name].to_json(), "updates": nets.updates, **info}
        write_json(folder / "config.json", config)
        fault_pause("checkpoint")
    if extra is not None:
        extra(temp)
    fsync_tree(temp)  # files and folder entries durable before the rename makes them the checkpoint
    os.replace(temp, final)
    write_atomic(root / "current", (label + "\n").encode())
    return final


OPTIM_TENSORS = "optim.safetensors"
OPTIM_GROUPS = "optim.json"
LEGACY_OPTIM = "optim.pt"  # written before optimiser states left pickle; not loaded


def flatten_optimisers(
    optimisers: dict[str, torch.optim.Optimizer],
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Optimiser state dicts as flat tensors (`<name>/<param index>/<key>`) plus their
    JSON-able param groups, so that a checkpoint never needs an unpickler to load."""
    tensors: dict[str, torch.Tensor] = {}
    groups: dict[str, Any] = {}
    for name, optimiser in optimisers.items():
        state = optimiser.state_dict()
        for index, slots in state["state"].items():
            for key, value in slots.items():
                tensors[f"{name}/{index}/{key}"] = torch.as_tensor(value).detach().contiguous()
        groups[name] = state["param_groups"]
    return tensors, groups


def unflatten_optimiser(
    name: str, tensors: dict[str, torch.Tensor], groups: dict[str, Any]
) -> dict[str, Any]:
    """The state dict `flatten_optimisers` wrote for optimiser `name`."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        owner, index, slot = key.split("/")
        if owner == name:
            state.setdefault(int(index), {})[slot] = value
    param_groups = groups[name]
    if not isinstance(param_groups, list):
        raise TypeError(f"param groups of {name!r} are not a list")
    return {"state": state, "param_groups": param_groups}


def free_label(run_dir: Path, label: str) -> str:
    """`label`, or `label.2`, `.3` ... where a checkpoint of that name exists (none replaced)."""
    name, copy = label, 1
    while (run_dir / "checkpoints" / name).exists():
        copy += 1
        name = f"{label}.{copy}"
    return name


def current_checkpoint(run_dir: Path) -> Path | None:
    """The folder `checkpoints/current` names, or None before the first checkpoint (no
    `current` yet). A `current` that is empty or names no checkpoint folder is damage: an
    input error naming it, never a silent fresh start that would drop the trained residual."""
    pointer = run_dir / "checkpoints" / "current"
    if not pointer.exists() and not pointer.is_symlink():
        return None
    hint = "write the name of one of the checkpoint folders beside it into it"
    try:
        name = pointer.read_bytes().decode("utf-8").strip()
    except (OSError, ValueError) as error:
        raise damaged_file(pointer, error, "a damaged checkpoint pointer", hint) from None
    folder = pointer.parent / name
    if not name or name != Path(name).name or name.startswith(".") or not folder.is_dir():
        found = f"names {name!r}, not a checkpoint folder beside it" if name else "it is empty"
        raise damaged_file(pointer, ValueError(found), "a damaged checkpoint pointer", hint)
    return folder


def _damaged(path: Path, error: BaseException) -> InputError:
    hint = "evaluate or resume from another checkpoint"
    return damaged_file(path, error, "a damaged checkpoint file", hint)


def read_config(folder: Path, name: str = "config.json") -> dict[str, Any]:
    path = folder / name
    try:
        config = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise _damaged(path, ValueError("no such file")) from None
    except (OSError, ValueError) as error:
        raise _damaged(path, error) from None
    if not isinstance(config, dict):
        raise _damaged(path, ValueError("not a JSON object"))
    return config


def load_weights(module: torch.nn.Module, path: Path) -> None:
    """Load a safetensors state dict into `module`; a damaged or mismatched file is an input
    error that names it (never a traceback, never a pickle)."""
    try:
        module.load_state_dict(load_file(str(path)))
    except (SafetensorError, RuntimeError, OSError) as error:
        raise _damaged(path, error) from None


def _dims(folder: Path) -> tuple[dict[str, Any], ResidualDims]:
    saved = read_config(folder)
    if "dims" not in saved:
        raise _damaged(folder / "config.json", ValueError("no 'dims' (the network sizes)"))
    try:
        return saved, ResidualDims.from_json(saved["dims"])
    except ValueError as error:
        raise _damaged(folder / "config.json", error) from None


def _built(folder: Path, build: Callable[[], T]) -> T:
    """`build()`: networks of the sizes config.json states; sizes that cannot be built (too
    big to allocate) are a damaged config.json, not a traceback."""
    try:
        return build()
    except (RuntimeError, MemoryError) as error:
        raise _damaged(folder / "config.json", error) from None


def load_actor(run_dir: Path, contract: str, checkpoint: Path | None = None) -> ResidualActor:
    """The residual actor of `contract` from a run's current (or given) checkpoint, in eval mode."""
    folder = _contract_folder(run_dir, contract, checkpoint)
    _, dims = _dims(folder)
    actor = _built(folder, lambda: ResidualActor(dims))
    load_weights(actor, folder / "actor.safetensors")
    return actor.eval()


def load_critic(run_dir: Path, contract: str, checkpoint: Path | None = None) -> TwinCritic:
    """The twin critics of `contract` from a run's current (or given) checkpoint, in eval mode
    (EXPO-FT's choice among the base's samples deploys them beside the actor)."""
    folder = _contract_folder(run_dir, contract, checkpoint)
    _, dims = _dims(folder)
    critic = _built(folder, lambda: TwinCritic(dims))
    load_weights(critic, folder / "critic.safetensors")
    if not dims.critic_sees_nominal:
        problem = ValueError("dims.critic_sees_nominal is not set: Q(s, U) cannot rank A-bar")
        raise _damaged(folder / "config.json", problem)
    return critic.eval()


def load_networks(
    run_dir: Path, contract: str, config: LearnerConfig, checkpoint: Path | None = None
) -> tuple[Networks, ResidualDims]:
    """Every network and optimiser state of `contract`, to continue training (resume)."""
    folder = _contract_folder(run_dir, contract, checkpoint)
    saved, dims = _dims(folder)
    nets = _built(folder, lambda: make_networks(dims, config))
    for module in _MODULES:
        load_weights(getattr(nets, module), folder / f"{module}.safetensors")
    try:
        nets.updates = int(saved["updates"])
    except (KeyError, TypeError, ValueError) as error:
        raise _damaged(folder / "config.json", error) from None
    _load_optimisers(folder, nets)
    return nets, dims


def _load_optimisers(folder: Path, nets: Networks) -> None:
    if not (folder / OPTIM_TENSORS).exists() and (folder / LEGACY_OPTIM).exists():
        raise InputError(
            f"{folder / LEGACY_OPTIM}: an optimiser state pickled by an older parts, which this "
            "version does not load (checkpoints load without pickle); its residual still "
            "evaluates (`parts eval`), but to train on, start a new run"
        )
    path = folder / OPTIM_TENSORS
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as error:
        raise _damaged(path, error) from None
    groups = read_config(folder, OPTIM_GROUPS)
    try:
        nets.actor_optim.load_state_dict(unflatten_optimiser("actor", tensors, groups))
        nets.critic_optim.load_state_dict(unflatten_optimiser("critic", tensors, groups))
    except (KeyError, TypeError, ValueError, RuntimeError) as error:  # either file may be at fault
        raise _damaged(folder / f"{OPTIM_TENSORS} with {OPTIM_GROUPS}", error) from None


def check_owner(folder: Path, contract: Contract) -> dict[str, Any]:
    """The config of the checkpoint in `folder` (`ckpt_N/<name>`), which must be `contract`'s,
    of its task."""
    saved = read_config(folder)
    if saved.get("contract") != contract.name or saved.get("task", contract.task) != contract.task:
        raise InputError(
            "a checkpoint belongs to another contract or task",
            [
                Problem(
                    what=f"{saved.get('contract')!r} of {saved.get('task', '?')}",
                    where=str(folder / "config.json"),
                    hint=f"expected {contract.name!r} of {contract.task}",
                )
            ],
        )
    return saved


def _contract_folder(run_dir: Path, contract: str, checkpoint: Path | None) -> Path:
    folder = checkpoint or current_checkpoint(run_dir)
    if folder is None:
        raise InputError(f"{run_dir}: no checkpoint yet (checkpoints/current is missing)")
    if not (folder / contract / "actor.safetensors").exists():
        raise InputError(f"{folder}: no checkpoint of contract {contract!r}")
    return folder / contract
