"""The network edges: a robot behind `parts robot serve`, a base policy behind openpi.

The runtime names its backend and base policy with one string each and calls:

- `resolve_backend("sim" | "remote://HOST:PORT" | "module:Class", task)`
- `resolve_base_policy(None | "bundled" | "ws://HOST:PORT" | CHECKPOINT, task_spec)`

Link failures raise `parts_cli.serve.errors.LinkError` (a `RobotFault`): the runtime
records the attempt in progress as failed, never as a success, and the command ends (exit 1).
"""

from __future__ import annotations

import difflib
import importlib
import os
from pathlib import Path
from typing import Any, cast

from parts_cli.backends.protocol import Backend
from parts_cli.catalogue import TaskSpec
from parts_cli.errors import InputError, PartsRuntimeError, Problem
from parts_cli.policy.protocol import BasePolicy
from parts_cli.safety import CommandGuard, GuardedBackend, RobotConfig

TOKEN_ENV = "PARTS_ROBOT_TOKEN"
POLICY_TOKEN_ENV = "PARTS_POLICY_TOKEN"
BACKEND_FORMS = "sim, remote://HOST:PORT, or module:Class"

__all__ = ["CommandGuard", "resolve_backend", "resolve_base_policy", "fetch_catalogue", "TOKEN_ENV"]


def _import_backend_class(spec_str: str) -> type:
    module_name, _, class_name = spec_str.partition(":")
    try:
        module = importlib.import_module(module_name)
    except (ImportError, ValueError, TypeError) as error:  # ":X" (no module), ".mod" (relative)
        raise InputError(
            f"--backend {spec_str}: cannot import module {module_name!r} ({error})"
        ) from None
    backend_class = getattr(module, class_name, None)
    if not isinstance(backend_class, type):
        names = [name for name in dir(module) if not name.startswith("_")]
        close = difflib.get_close_matches(class_name, names, n=1)
        hint = (
            f"did you mean {close[0]}?"
            if close
            else "name a class that implements the backend protocol"
        )
        raise InputError(
            f"--backend {spec_str}: module {module_name} has no class {class_name!r} ({hint})"
        )
    return backend_class


def resolve_backend(
    spec_str: str,
    task: str,
    *,
    token: str | None = None,
    guarded: bool = True,
    robot_config: RobotConfig | None = None,
    **kw: Any,
) -> Backend:
    """The backend named by `--backend`, running `task`.

    `sim`: the MuJoCo sim (`kw` go to `SimBackend`). `remote://HOST:PORT`: a robot server,
    authenticated with `token` (default: $PARTS_ROBOT_TOKEN); it must serve `task`, and
    guards every command itself. `module:Class`: a class implementing the backend protocol,
    built as `Class(task=task, **kw)`; a robot in this process, so it runs behind a
    `GuardedBackend` with the catalogue's ranges and `robot_config`'s limits, checked
    against the driver's own catalogue (a mismatch is an input error naming the file, and the
    driver is closed); `guarded=False`: the caller guards it, as `parts robot serve` does.
    A `robot_config` for another form is an input error: a served robot's server applies its
    own, and the sim runs unguarded (serve it to try limits on it).
    """
    if robot_config is not None and not (":" in spec_str and "://" not in spec_str):
        raise InputError(
            f"--robot-config {robot_config.source}: guards a robot driven in-process "
            f"(--backend module:Class), not --backend {spec_str}",
            [
                Problem(
                    what="a robot server applies its own configuration",
                    where="--robot-config",
                    hint="parts robot serve --robot-config FILE (the sim too)",
                )
            ],
        )
    if spec_str == "sim":
        from parts_cli.backends.sim import make_sim_backend

        return cast(Backend, make_sim_backend(task, **kw))
    if spec_str.startswith("remote://"):
        from parts_cli.serve.remote_backend import connect_remote

        backend = connect_remote(spec_str, token or os.environ.get(TOKEN_ENV), **kw)
        if task and backend.spec.name != task:
            backend.close()
            raise InputError(
                f"--backend {spec_str} serves task {backend.spec.name!r}, not {task!r}"
            )
        return backend
    if ":" in spec_str and "://" not in spec_str:
        backend = _build_backend(spec_str, _import_backend_class(spec_str), task, kw)
        if not isinstance(backend, Backend):
            raise InputError(
                f"--backend {spec_str}: the object does not implement the backend protocol"
            )
        if not guarded:
            return backend
        config = robot_config or RobotConfig()
        try:
            return cast(Backend, GuardedBackend(backend, config.safety, config.source))
        except BaseException:  # limits that do not fit its catalogue: release the driver
            close = getattr(backend, "close", None)
            if callable(close):
                close()
            raise
    raise InputError(
        f"unknown backend {spec_str!r}",
        [Problem(what=f"expected {BACKEND_FORMS}", where="--backend")],
    )


def _build_backend(spec_str: str, cls: Any, task: str | None, kw: dict[str, Any]) -> Any:
    """`cls(task=task, **kw)`: a constructor that does not take those is the flag's mistake
    (exit 2), one that fails inside is the robot's (exit 1); neither shows a traceback."""
    import inspect

    try:
        inspect.signature(cls).bind(task=task, **kw)
    except TypeError as error:
        raise InputError(
            f"--backend {spec_str}: the class cannot be built as {cls.__name__}(task=...): {error}"
        ) from None
    except ValueError:  # no signature to read (a builtin): let the call say
        pass
    try:
        return cls(task=task, **kw)
    except (InputError, PartsRuntimeError):
        raise
    except Exception as error:
        raise PartsRuntimeError(
            f"--backend {spec_str}: building the robot failed: {type(error).__name__}: {error}"
        ) from error


def resolve_base_policy(
    spec_str: str | None, task_spec: TaskSpec, *, config: Path | None = None, seed: int = 0
) -> BasePolicy:
    """The base policy named by `--base-policy`.

    None / `bundled`: the checkpoint shipped with the package. `ws://HOST:PORT[#MAPPING]`: a
    policy served by openpi (or `parts base serve`), observations mapped by MAPPING (a preset,
    `droid`, `aloha` or `parts`, or a mapping YAML file; see `parts_cli.serve.openpi_mapping`;
    default: the YAML `config`, else `parts`), with $PARTS_POLICY_TOKEN as its API key where
    set. The fragment stays on this side: it is never sent to the server, and a run records
    it with the base policy, so `parts eval` and `--resume` map the same way. Anything else:
    a checkpoint folder. `seed`
    seeds a local policy's initial noise (a served policy draws its own).
    """
    if spec_str is None or spec_str == "bundled":
        from parts_cli.policy.base import load_base_policy

        return load_base_policy(spec=task_spec, seed=seed)
    if spec_str.startswith(("ws://", "wss://")):
        from parts_cli.serve.link import parse_ws_url
        from parts_cli.serve.openpi_client import connect_openpi_policy
        from parts_cli.serve.openpi_mapping import is_preset, load_mapping, load_preset

        url, _, fragment = spec_str.partition("#")
        parse_ws_url(url, url.split("://", 1)[0])  # a malformed address is an input error
        if not fragment:
            mapping = load_mapping(config)
        elif is_preset(fragment):
            mapping = load_preset(fragment)
        else:
            mapping = load_mapping(Path(fragment))
        token = os.environ.get(POLICY_TOKEN_ENV)
        return connect_openpi_policy(url, task_spec, mapping, token)
    from parts_cli.policy.base import load_base_policy

    return load_base_policy(path=Path(spec_str), spec=task_spec, seed=seed)


def fetch_catalogue(url: str, token: str | None = None) -> TaskSpec:
    """The TaskSpec a robot server publishes (for `parts contract validate --backend remote://...`)."""
    from parts_cli.serve.remote_backend import fetch_catalogue as fetch

    token = token or os.environ.get(TOKEN_ENV)
    if not token:
        raise InputError(
            f"reading the catalogue of {url} needs the robot server's token (--token or ${TOKEN_ENV})"
        )
    return fetch(url, token)
