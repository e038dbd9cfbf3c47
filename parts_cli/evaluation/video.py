"""MP4s of evaluation episodes: the head and wrist cameras side by side.

Files are H.264 (yuv420p, `faststart`), encoded by PyAV's libx264, so browsers, notebooks
and GitHub play them as well as desktop players. Where PyAV lacks an H.264 encoder, OpenCV's
MPEG-4 Part 2 (`mp4v`) is the fallback; desktop players read that, browsers do not
(`VideoWriter.codec` tells which one a file got).

A `FrameRecorder` wraps the backend the runtime drives (composition, not a runtime hook):
after every `every`-th control step it renders the named cameras through the backend's
`render(camera, width, height)` (the sim's; a real robot backend may offer the same) and
writes one frame. Nothing is recorded for a backend without `render`.
"""

from __future__ import annotations

import contextlib
import functools
import os
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from parts_cli.backends.protocol import Observation
from parts_cli.errors import PartsRuntimeError
from parts_cli.writes import fsync_folder

VIDEO_FPS = 15.0  # default frames per second (every 2nd step of 30 Hz control)
# One encoder thread: evaluation workers already run one per core.
H264_OPTIONS = {"crf": "23", "preset": "veryfast", "threads": "1"}


@functools.cache
def h264_available() -> bool:
    """Whether PyAV can encode H.264 here (found out once per process)."""
    try:
        import av

        av.codec.Codec("libx264", "w")
    except Exception:  # no PyAV, or a build of it without libx264
        return False
    return True


class VideoWriter:
    """An MP4 written under a temporary name and renamed into place when closed.

    Width and height are rounded up to even numbers (yuv420p needs them); frames of another
    size are resized to the file's.
    """

    def __init__(self, path: Path, width: int, height: int, fps: float = VIDEO_FPS) -> None:
        self.path = path
        self.temp = path.parent / f".tmp-{path.stem}-{os.getpid()}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        self.size = (width + width % 2, height + height % 2)
        self.codec = "h264" if h264_available() else "mp4v"
        self.frames = 0
        if self.codec == "h264":
            self._open_h264(fps)
        else:
            self._open_mp4v(fps)

    def _open_h264(self, fps: float) -> None:
        import av

        try:
            self._container = av.open(
                str(self.temp), mode="w", format="mp4", options={"movflags": "+faststart"}
            )
        except OSError as error:
            raise PartsRuntimeError(f"{self.path}: cannot write the video: {error}") from None
        stream = self._container.add_stream(
            "libx264", rate=Fraction(fps).limit_denominator(1000), options=H264_OPTIONS
        )
        stream.width, stream.height = self.size
        stream.pix_fmt = "yuv420p"
        self._stream = stream

    def _open_mp4v(self, fps: float) -> None:
        import cv2

        self._writer = cv2.VideoWriter(
            str(self.temp), cv2.VideoWriter.fourcc(*"mp4v"), fps, self.size
        )
        if not self._writer.isOpened():
            raise PartsRuntimeError(f"{self.path}: OpenCV cannot open an MP4 writer (codec mp4v)")

    def write(self, rgb: np.ndarray) -> None:
        """rgb (H, W, 3) uint8 in RGB order."""
        import cv2

        if (rgb.shape[1], rgb.shape[0]) != self.size:
            rgb = cv2.resize(rgb, self.size)
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if self.codec == "h264":
            import av

            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
        else:
            self._writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> Path:
        """Finish the file, make it durable and move it into place; its path. A file that
        cannot be finished leaves nothing behind, not even its temporary."""
        try:
            if self.codec == "h264":
                for packet in self._stream.encode():  # flush the encoder's delayed frames
                    self._container.mux(packet)
                self._container.close()
            else:
                self._writer.release()
            with open(self.temp, "rb") as handle:
                os.fsync(handle.fileno())
            os.replace(self.temp, self.path)
        except BaseException:
            self.temp.unlink(missing_ok=True)
            raise
        fsync_folder(self.path.parent)
        return self.path

    def abandon(self) -> None:
        """Close without keeping anything (an episode that failed half-way)."""
        with contextlib.suppress(Exception):
            if self.codec == "h264":
                self._container.close()
            else:
                self._writer.release()
        self.temp.unlink(missing_ok=True)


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
        # the file plays in robot time: one frame per `every` control steps of the backend's rate
        fps = float(self._backend.spec.control_hz) / self.every
        self.writer = VideoWriter(path, self.side * len(self.cameras), self.side, fps)
        self._steps = 0

    def finish(self) -> Path | None:
        writer, self.writer = self.writer, None
        return writer.close() if writer is not None else None

    def abandon(self) -> None:
        """Drop the file being recorded (its episode did not finish)."""
        writer, self.writer = self.writer, None
        if writer is not None:
            writer.abandon()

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
