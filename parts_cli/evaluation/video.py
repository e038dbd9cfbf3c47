"""MP4s of evaluation episodes: the head and wrist cameras side by side, via cv2.VideoWriter.

A `FrameRecorder` wraps the backend the runtime drives (composition, not a runtime hook):
after every `every`-th control step it renders the named cameras through the backend's
`render(camera, width, height)` (the sim's; a real robot backend may offer the same) and
writes one frame. Nothing is recorded for a backend without `render`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from parts_cli.backends.protocol import Observation
from parts_cli.errors import PartsRuntimeError

VIDEO_FPS = 15.0  # frames per second of the written file (every 2nd step of 30 Hz control)


class VideoWriter:
    """An MP4 written under a temporary name and renamed into place when closed."""

    def __init__(self, path: Path, width: int, height: int, fps: float = VIDEO_FPS) -> None:
        import cv2

        self.path = path
        self.temp = path.parent / f".tmp-{path.stem}-{os.getpid()}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        self.size = (width, height)
        self.writer = cv2.VideoWriter(
            str(self.temp), cv2.VideoWriter.fourcc(*"mp4v"), fps, self.size
        )
        if not self.writer.isOpened():
            raise PartsRuntimeError(f"{path}: OpenCV cannot open an MP4 writer (codec mp4v)")
        self.frames = 0

    def write(self, rgb: np.ndarray) -> None:
        """rgb (H, W, 3) uint8 in RGB order."""
        import cv2

        if (rgb.shape[1], rgb.shape[0]) != self.size:
            rgb = cv2.resize(rgb, self.size)
        self.writer.write(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> Path:
        self.writer.release()
        os.replace(self.temp, self.path)
        return self.path


def camera_names(backend: Any) -> list[str]:
    """The head camera and one wrist camera per arm, as the sim names them."""
    arms = list(getattr(backend.spec, "arms", ()))
    return ["head", *(f"{arm}_wrist" for arm in arms)]


class FrameRecorder:
    """A Backend that delegates everything and records frames of the episode it steps."""

    def __init__(self, backend: Any, every: int = 2, side: int = 240) -> None:
        self._backend = backend
        self.every = every
        self.side = side
        self.cameras = camera_names(backend)
        self.writer: VideoWriter | None = None
        self._steps = 0

    def __getattr__(self, name: str) -> Any:  # spec, human, observe, primitive ...
        return getattr(self._backend, name)

    @property
    def can_render(self) -> bool:
        return callable(getattr(self._backend, "render", None))

    def start(self, path: Path) -> None:
        """Record the next frames into `path` (call before the episode's reset)."""
        self.writer = VideoWriter(path, self.side * len(self.cameras), self.side)
        self._steps = 0

    def finish(self) -> Path | None:
        writer, self.writer = self.writer, None
        return writer.close() if writer is not None else None

    def reset(self, seed: int) -> Observation:
        obs: Observation = self._backend.reset(seed)
        self._frame()
        return obs

    def step(self, action: np.ndarray) -> Observation:
        obs: Observation = self._backend.step(action)
        self._steps += 1
        if self._steps % self.every == 0:
            self._frame()
        return obs

    def _frame(self) -> None:
        if self.writer is None or not self.can_render:
            return
        views = [self._backend.render(camera, self.side, self.side) for camera in self.cameras]
        self.writer.write(np.concatenate(views, axis=1))  # (side, side * cameras, 3)
