"""Frame sources behind one interface, and the video writer that records them.

Owns: :class:`FrameSource` (``read() -> CapturedFrame | None``, ``close()``), its OpenCV
kinds — a video file (:class:`VideoFileSource`) and a camera device through
``cv2.VideoCapture`` (:class:`CameraDeviceSource`) — the ``"file:PATH" | "device:N"`` spec
of :func:`open_source`, and :class:`VideoWriter`, which writes frames losslessly (FFV1 in
Matroska) so that the estimator gives the same estimates on the file as on the live frames.

Every source yields the same :class:`CapturedFrame` (BGR uint8, its index and time), as
does the one-process loop's rendered source (``seaservo.loop.frames``), so the estimator
cannot tell a recorded tank run from the simulation.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Protocol

import cv2
import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from common.config import Config

__all__ = [
    "CameraDeviceSource",
    "CapturedFrame",
    "FrameSource",
    "SourceBase",
    "VideoFileSource",
    "VideoWriter",
    "open_source",
    "read_states_csv",
    "write_states_csv",
]

U8Array = npt.NDArray[np.uint8]
FloatArray = npt.NDArray[np.float64]

#: Codecs :class:`VideoWriter` can use: FourCC and whether it is lossless.
CODECS: dict[str, tuple[str, bool]] = {"ffv1": ("FFV1", True), "mjpg": ("MJPG", False)}


@dataclass(frozen=True)
class CapturedFrame:
    """One image: ``image`` BGR uint8 (height, width, 3), its ``index`` in the source and
    time ``t_s`` (s from the source's start); ``truth`` the true state (simulation only)."""

    index: int
    t_s: float
    image: U8Array
    truth: tuple[float, float, float, float] | None = None


class FrameSource(Protocol):
    """Anything that yields frames: ``read()`` returns the next one or None at the end."""

    def read(self) -> CapturedFrame | None:
        """Return the next frame, or None when the source is exhausted or failed."""
        ...

    def close(self) -> None:
        """Release the source (idempotent)."""
        ...


class SourceBase:
    """Context-manager and iterator support for the sources (a subclass gives ``read``
    and, when it holds something, ``close``)."""

    def read(self) -> CapturedFrame | None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        """Release the source (idempotent)."""

    def __iter__(self) -> Iterator[CapturedFrame]:
        while (frame := self.read()) is not None:
            yield frame

    def __enter__(self) -> SourceBase:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class _CaptureSource(SourceBase):
    """A ``cv2.VideoCapture`` read frame by frame (file or device)."""

    def __init__(self, capture: cv2.VideoCapture, what: str) -> None:
        if not capture.isOpened():
            capture.release()
            raise OSError(f"cannot open {what}")
        self._cap: cv2.VideoCapture | None = capture
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self.dt = 1.0 / fps if fps > 0 else 0.0
        self._k = 0

    def read(self) -> CapturedFrame | None:
        """Return the next decoded frame (BGR uint8), or None at the end / on a failure."""
        if self._cap is None:
            return None
        ok, image = self._cap.read()
        if not ok or image is None:
            return None
        k = self._k
        self._k += 1
        return CapturedFrame(index=k, t_s=k * self.dt, image=np.asarray(image, dtype=np.uint8))

    def close(self) -> None:
        """Release the capture (idempotent)."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class VideoFileSource(_CaptureSource):
    """Frames decoded from a video file (any container / codec OpenCV's FFmpeg reads)."""

    def __init__(self, path: str | Path) -> None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"video file not found: {p}")
        super().__init__(cv2.VideoCapture(str(p), cv2.CAP_FFMPEG), f"video file {p}")


class CameraDeviceSource(_CaptureSource):
    """Frames from a camera device (``/dev/videoN`` index or path) via ``cv2.VideoCapture``,
    asked for the configured image size."""

    def __init__(self, device: int | str, width: int, height: int) -> None:
        cap = cv2.VideoCapture(device)
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        super().__init__(cap, f"camera device {device!r}")


def open_source(spec: str, cfg: Config) -> FrameSource:
    """Return the OpenCV source named by ``spec``: ``"file:PATH"`` or ``"device:N"``
    (index) / ``"device:/dev/video0"``. (A camera stream is ``common.video``;
    rendered frames are the one-process loop's, ``seaservo.loop.frames``.)

    Raises ValueError for an unknown spec, OSError if a file or device cannot be opened.
    """
    if spec.startswith("file:"):
        return VideoFileSource(spec[len("file:") :])
    if spec.startswith("device:"):
        dev = spec[len("device:") :]
        return CameraDeviceSource(
            int(dev) if dev.isdigit() else dev, cfg.camera.width, cfg.camera.height
        )
    raise ValueError(f"unknown frame source {spec!r}: use 'file:PATH' or 'device:N'")


class VideoWriter:
    """Writes BGR uint8 frames of one size to a video file.

    ``codec="ffv1"`` (default) is lossless (use a ``.mkv`` name); ``"mjpg"`` is lossy but
    widely readable (``.avi``). Raises OSError if OpenCV cannot open the writer.
    """

    def __init__(
        self, path: str | Path, fps: float, size: tuple[int, int], codec: str = "ffv1"
    ) -> None:
        if codec not in CODECS:
            raise ValueError(f"unknown codec {codec!r}: choose from {sorted(CODECS)}")
        fourcc, self.lossless = CODECS[codec]
        self.path = Path(path)
        self.size = size
        self._writer = cv2.VideoWriter(
            str(self.path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*fourcc), float(fps), size
        )
        if not self._writer.isOpened():
            raise OSError(f"cannot open a {codec} video writer for {self.path}")
        self.frames = 0

    def write(self, image: U8Array) -> None:
        """Append one BGR uint8 frame of the recorder's size (ValueError otherwise)."""
        if image.dtype != np.uint8 or image.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"frame must be uint8 {(self.size[1], self.size[0], 3)}")
        self._writer.write(image)
        self.frames += 1

    def close(self) -> None:
        """Finish the file (idempotent)."""
        self._writer.release()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def write_states_csv(path: str | Path, states: Sequence[Sequence[float]], dt: float) -> None:
    """Write ``k, t, chi, y, z, psi`` per state (the true states of a recording), SI units."""
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["k", "t", "chi", "y", "z", "psi"])
        for k, x in enumerate(states):
            w.writerow([k, f"{k * dt:.4f}", *(f"{float(v):.9f}" for v in x[:4])])


def read_states_csv(path: str | Path) -> FloatArray:
    """Return the states (n, 4) [chi, y, z, psi] of a CSV with those column names (e.g. a
    ``trajectory.csv`` of ``seaservo sim`` or a recording's sidecar). Raises ValueError
    when a column is missing or a value is not a number."""
    with Path(path).open(newline="") as fh:
        reader = csv.DictReader(fh)
        names = ("chi", "y", "z", "psi")
        if reader.fieldnames is None or not all(n in reader.fieldnames for n in names):
            raise ValueError(f"{path}: needs columns {', '.join(names)}")
        rows = [[float(row[n]) for n in names] for row in reader]
    if not rows:
        raise ValueError(f"{path}: no states")
    return np.array(rows, dtype=float)
