"""How a backend's observation becomes an openpi request, and a reply becomes a chunk.

A served openpi policy expects its own keys (DROID: `observation/exterior_image_1_left`,
`observation/joint_position`, ...; ALOHA: `state`, `images.cam_high`, ...). The mapping
names, per policy key, which of our signals, proprioception or camera fills it.
Dotted keys nest (`images.cam_high` -> `{"images": {"cam_high": ...}}`).

Images are resized with padding (aspect kept, black bars) to `image_size` square and sent
as uint8, HWC or CHW. The preset `parts` sends our whole Observation instead (used with
`parts base serve`, which reconstructs it exactly).

Feature vector z: if the reply carries `embedding_key`, that array (flattened, float32)
is z. Otherwise z is built here, deterministically and without learning:

    z = [ state sent to the policy (S) | first action, mean action of the chunk (2A)
        | per mapped camera: the image area-averaged to 4x4 RGB, scaled to [0, 1] (48) ]

so the residual still sees proprioception, the nominal chunk and a coarse view.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from parts_cli.backends.protocol import Observation
from parts_cli.contract.source import YamlFile, read_yaml_mapping
from parts_cli.errors import InputError
from parts_cli.serve.codec import observation_to_wire

IMAGE_CODE_SIZE = 4  # the fallback image encoder pools each image to 4x4 RGB


class StateField(BaseModel):
    """One state vector of the request, e.g. DROID's `observation/joint_position`."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    key: str
    """Policy key (dots nest)."""
    signals: list[str] = Field(default_factory=list)
    """Signal names, in order; empty means the backend's proprioception vector."""
    indices: list[int] | None = None
    """Entries of the proprioception vector to send (all when unset); ignored with `signals`."""
    size: int = Field(gt=0)
    """Length the policy expects; shorter vectors are zero-padded, longer ones are an error."""


class OpenPIMapping(BaseModel):
    """Observation mapping for a base policy served by openpi (`--base-policy ws://...`)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    preset: Literal["parts", "droid", "aloha", "custom"] = "parts"
    """Where the defaults came from; `parts` sends the whole Observation (our own server)."""
    state: list[StateField] = Field(default_factory=list)
    """State vectors of the request."""
    images: dict[str, str] = Field(default_factory=dict)
    """Policy key -> backend camera name."""
    image_size: int = Field(default=224, gt=0)
    """Square side images are resized (with padding) to."""
    channels_first: bool = False
    """Send images as (3, H, W) instead of (H, W, 3)."""
    prompt: str = ""
    """Language instruction sent with every query."""
    prompt_key: str = "prompt"
    """Policy key of the prompt."""
    actions_key: str = "actions"
    """Reply key of the action chunk, shape (C, A_policy)."""
    action_columns: list[int] | None = None
    """Columns of the reply's actions that give the task's coordinates, in the task's order."""
    embedding_key: str | None = None
    """Reply key of the policy's embedding; when present it is z."""
    noise_key: str | None = None
    """Request key for the flow head's initial noise, if the server accepts it."""
    execute_steps: int | None = Field(default=None, gt=0)
    """E: actions executed per query (default: the server's metadata, else all C)."""
    timeout_s: float = Field(default=30.0, gt=0)
    """Seconds to wait for one reply."""
    first_timeout_s: float = Field(default=180.0, gt=0)
    """Seconds to wait for the first reply (servers compile on their first query)."""


def droid_preset(exterior: str = "front", wrist: str = "wrist", prompt: str = "") -> OpenPIMapping:
    """DROID-style keys (pi0-FAST/pi05 DROID checkpoints): 7 joints + 1 gripper, two cameras."""
    return OpenPIMapping(
        preset="droid",
        state=[
            StateField(key="observation/joint_position", size=7),
            StateField(
                key="observation/gripper_position", signals=["right.gripper.opening"], size=1
            ),
        ],
        images={
            "observation/exterior_image_1_left": exterior,
            "observation/wrist_image_left": wrist,
        },
        prompt=prompt,
    )


def aloha_preset(
    high: str = "cam_high",
    left: str = "cam_left_wrist",
    right: str = "cam_right_wrist",
    prompt: str = "",
) -> OpenPIMapping:
    """ALOHA-style keys: a 14-D state and three CHW cameras nested under `images`."""
    return OpenPIMapping(
        preset="aloha",
        state=[StateField(key="state", size=14)],
        images={
            "images.cam_high": high,
            "images.cam_left_wrist": left,
            "images.cam_right_wrist": right,
        },
        channels_first=True,
        prompt=prompt,
    )


PRESETS = ("parts", "droid", "aloha")


def is_preset(name: str) -> bool:
    return name in PRESETS


def load_preset(name: str) -> OpenPIMapping:
    """A preset mapping by name (`--base-policy ws://HOST:PORT#droid`)."""
    if name == "droid":
        return droid_preset()
    if name == "aloha":
        return aloha_preset()
    return OpenPIMapping(embedding_key="embedding", noise_key="noise")


MAPPING_FILE = YamlFile(
    empty="the observation mapping is empty",
    empty_hint="write `preset: parts` to send the whole Observation",
    mapping_hint="write `preset: droid`, `state: [...]`, `images: [...]`",
    folder_hint="give the observation mapping's YAML file",
)


def load_mapping(path: Path | None) -> OpenPIMapping:
    """The mapping from a YAML file (`preset: droid` fills the rest from the preset), or `parts`.

    Read like a contract (`parts_cli.contract.source`): a file that is missing, not UTF-8,
    too large or not a single YAML mapping, and duplicate keys, are input errors naming it."""
    if path is None:
        return load_preset("parts")
    try:
        located = read_yaml_mapping(path, MAPPING_FILE)
    except InputError as error:
        raise InputError(f"cannot read the observation mapping {path}", error.problems) from None
    if located.problems:
        raise InputError(f"invalid observation mapping {path}", located.problems)
    raw = located.data
    base: dict[str, Any] = {}
    if raw.get("preset") == "droid":
        base = droid_preset().model_dump()
    elif raw.get("preset") == "aloha":
        base = aloha_preset().model_dump()
    elif raw.get("preset", "parts") == "parts":
        base = {"embedding_key": "embedding", "noise_key": "noise"}
    try:
        return OpenPIMapping.model_validate({**base, **raw})
    except ValidationError as error:
        problems = [
            located.problem(tuple(item["loc"]), item["msg"], key=item["type"] == "extra_forbidden")
            for item in error.errors()
        ]
        raise InputError(f"invalid observation mapping {path}", problems) from None


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (size, size, 3) uint8, aspect kept, centred on black."""
    height, width = image.shape[:2]
    if (height, width) == (size, size):
        return np.ascontiguousarray(image, dtype=np.uint8)
    scale = size / max(height, width)
    new_h, new_w = max(1, round(height * scale)), max(1, round(width * scale))
    resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
    canvas = np.zeros((size, size, 3), dtype=np.uint8)
    top, left = (size - new_h) // 2, (size - new_w) // 2
    canvas[top : top + new_h, left : left + new_w] = resized
    return canvas


def _nest(request: dict[str, Any], key: str, value: Any) -> None:
    *parents, leaf = key.split(".")
    node = request
    for part in parents:
        node = node.setdefault(part, {})
    node[leaf] = value


def state_vector(obs: Observation, state: StateField) -> np.ndarray:
    """The (size,) float32 vector of one state field."""
    if state.signals:
        missing = [name for name in state.signals if name not in obs.signals]
        if missing:
            raise InputError(
                f"observation mapping: {state.key} needs signals the backend lacks: {missing}"
            )
        values = np.array([obs.signals[name] for name in state.signals], dtype=np.float32)
    else:
        proprio = np.asarray(obs.proprio, dtype=np.float32)
        values = proprio if state.indices is None else proprio[state.indices]
    if values.size > state.size:
        raise InputError(
            f"observation mapping: {state.key} has {values.size} values, size is {state.size}"
        )
    return np.pad(values.ravel(), (0, state.size - values.size))


def mapped_images(obs: Observation, mapping: OpenPIMapping) -> dict[str, np.ndarray]:
    """Policy key -> (S, S, 3) uint8 image, resized with padding."""
    images = {}
    for key, camera in mapping.images.items():
        if camera not in obs.images:
            raise InputError(
                f"observation mapping: {key} reads camera {camera!r}, the backend has {sorted(obs.images)}"
            )
        images[key] = resize_with_pad(obs.images[camera], mapping.image_size)
    return images


def build_request(
    obs: Observation, mapping: OpenPIMapping, noise: np.ndarray | None = None
) -> dict[str, Any]:
    """The openpi request for one query."""
    request: dict[str, Any] = {}
    if mapping.preset == "parts":
        request["observation"] = observation_to_wire(obs)
    for state in mapping.state:
        _nest(request, state.key, state_vector(obs, state))
    for key, image in mapped_images(obs, mapping).items():
        _nest(
            request, key, np.transpose(image, (2, 0, 1)).copy() if mapping.channels_first else image
        )
    _nest(request, mapping.prompt_key, mapping.prompt)
    if noise is not None and mapping.noise_key:
        _nest(request, mapping.noise_key, np.asarray(noise, dtype=np.float32))
    return request


def image_code(image: np.ndarray) -> np.ndarray:
    """The fallback image encoder: (H, W, 3) uint8 -> (48,) float32 in [0, 1]."""
    pooled = cv2.resize(image, (IMAGE_CODE_SIZE, IMAGE_CODE_SIZE), interpolation=cv2.INTER_AREA)
    return pooled.astype(np.float32).ravel() / 255.0


def fallback_features(obs: Observation, mapping: OpenPIMapping, chunk: np.ndarray) -> np.ndarray:
    """z when the server sends no embedding (see the module docstring); chunk is (C, A)."""
    parts = [state_vector(obs, state) for state in mapping.state]
    if not mapping.state:
        parts.append(np.asarray(obs.proprio, dtype=np.float32).ravel())
    parts += [chunk[0], chunk.mean(axis=0)]
    parts += [image_code(image) for image in mapped_images(obs, mapping).values()]
    return np.concatenate(parts).astype(np.float32)


def blank_observation(mapping: OpenPIMapping, proprio_dim: int) -> Observation:
    """A neutral observation that fills every mapped key, for the probe query."""
    signals = {name: 0.0 for state in mapping.state for name in state.signals}
    size = mapping.image_size
    images = {
        camera: np.full((size, size, 3), 127, dtype=np.uint8) for camera in mapping.images.values()
    }
    return Observation(
        time=0.0,
        proprio=np.zeros(proprio_dim, dtype=np.float32),
        signals=signals,
        signal_times=dict.fromkeys(signals, 0.0),
        images=images,
    )
