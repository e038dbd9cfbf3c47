"""Image-derived evidence from the wrist camera, computed with OpenCV.

The wrist camera looks down between the fingers; the finger pads appear as dark
bands at the image's left and right edges. From one RGB frame:

- `wrist.brick_pixels`: brick-coloured pixels (saturated red/green/blue) in the
  central region (the middle half of the image in both directions);
- `wrist.brick_centered`: the largest brick-coloured blob's centroid (image moments)
  lies within 18% of the image side from the centre and the blob is not tiny;
- `wrist.brick_held`: in the central rows, brick-coloured pixels fill at least 75%
  of the columns between the inner edges of the two pads (nothing but brick between
  the fingers), and the pads are closer together than when fully open.

Frames are rendered at `evidence_every` control steps (10 Hz at 30 Hz control);
between renders the values and their older capture time persist.
"""

from __future__ import annotations

import cv2
import mujoco
import numpy as np

from parts_cli.errors import PartsRuntimeError

SATURATION_MIN = 110
VALUE_MIN = 50
PAD_VALUE_MAX = 45  # finger pads are near-black
CENTRE_TOLERANCE = 0.18
MIN_BLOB_FRACTION = 0.01
HELD_FILL = 0.75
WRIST_SIGNALS = ("wrist.brick_centered", "wrist.brick_held", "wrist.brick_pixels")


def brick_mask(rgb: np.ndarray) -> np.ndarray:
    """(H, W) uint8 mask of saturated, bright pixels (the bricks' colours)."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    return cv2.inRange(hsv, (0, SATURATION_MIN, VALUE_MIN), (180, 255, 255))


def _centred(mask: np.ndarray) -> bool:
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return False
    largest = max(contours, key=cv2.contourArea)
    moments = cv2.moments(largest)
    side = mask.shape[0]
    if moments["m00"] < MIN_BLOB_FRACTION * side * side:
        return False
    cx, cy = moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]
    centre = (side - 1) / 2
    return max(abs(cx - centre), abs(cy - centre)) <= CENTRE_TOLERANCE * side


def _held(rgb: np.ndarray, mask: np.ndarray) -> bool:
    """Brick pixels fill the span between the pads' inner edges in the central rows."""
    height, width = mask.shape
    rows = slice(int(height * 0.4), int(height * 0.6))
    gray = cv2.cvtColor(rgb[rows], cv2.COLOR_RGB2GRAY)
    dark = (gray <= PAD_VALUE_MAX).mean(axis=0) > 0.5  # (W,) pad columns
    half = width // 2
    left = np.nonzero(dark[:half])[0]
    right = np.nonzero(dark[half:])[0]
    if len(left) == 0 or len(right) == 0:
        return False
    inner_left, inner_right = left.max() + 1, half + right.min()
    if inner_right - inner_left < 2 or inner_left < width * 0.05:
        return False  # pads not visible inside the frame: fully open
    fill = (mask[rows, inner_left:inner_right] > 0).mean()
    return bool(fill >= HELD_FILL)


def wrist_evidence(rgb: np.ndarray) -> dict[str, float]:
    """The three wrist signals of one frame."""
    mask = brick_mask(rgb)
    height, width = mask.shape
    central = mask[height // 4 : 3 * height // 4, width // 4 : 3 * width // 4]
    return {
        "wrist.brick_centered": float(_centred(mask)),
        "wrist.brick_held": float(_held(rgb, mask)),
        "wrist.brick_pixels": float(np.count_nonzero(central)),
    }


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """An offscreen renderer; without a GL context, a runtime error that says how to get one."""
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as error:  # mujoco raises FatalError or RuntimeError depending on the platform
        raise PartsRuntimeError(
            f"offscreen rendering is unavailable ({error}); set MUJOCO_GL=egl before mujoco is "
            "first imported and install libegl1 libegl-mesa0 libgl1-mesa-dri, or run with evidence off"
        ) from None


class WristCamera:
    """Renders each arm's wrist camera and keeps the latest evidence with its capture time."""

    def __init__(self, model: mujoco.MjModel, cameras: dict[str, int], size: int) -> None:
        self.renderer = make_renderer(model, size, size)
        self.cameras = cameras
        self.values: dict[str, float] = {}
        self.times: dict[str, float] = {}
        self.clear()

    def clear(self) -> None:
        for arm in self.cameras:
            for name in WRIST_SIGNALS:
                self.values[self.key(arm, name)] = 0.0
                self.times[self.key(arm, name)] = -1.0

    def key(self, arm: str, name: str) -> str:
        """Published name: bare for the first arm (the catalogue's names), prefixed otherwise."""
        first = next(iter(self.cameras))
        return name if arm == first else f"{arm}.{name}"

    def frame(self, data: mujoco.MjData, arm: str) -> np.ndarray:
        """(S, S, 3) uint8 image of one arm's wrist camera."""
        self.renderer.update_scene(data, camera=self.cameras[arm])
        return self.renderer.render()

    def capture(self, data: mujoco.MjData, time: float) -> None:
        """Render every wrist camera now and recompute its evidence."""
        for arm in self.cameras:
            for name, value in wrist_evidence(self.frame(data, arm)).items():
                self.values[self.key(arm, name)] = value
                self.times[self.key(arm, name)] = time

    def close(self) -> None:
        self.renderer.close()
