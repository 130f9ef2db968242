"""Helpers for the camera tests: a lens file as OpenCV writes it, and a sender that streams
rendered, numbered frames at the camera's rate."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from bench.bench_stream import marked
from common.config import default_config
from services.simplant.camera import UnderwaterCamera
from services.simplant.stream import CameraStreamer

#: A wide-angle lens with strong barrel distortion, like a ROV's low-light camera.
K = np.array([[470.0, 0.0, 322.0], [0.0, 468.0, 236.0], [0.0, 0.0, 1.0]])
DIST = np.array([[-0.30, 0.11, 0.0008, -0.0006, -0.02]])


def write_calibration(
    path: Path, K: np.ndarray = K, dist: np.ndarray = DIST, size: tuple[int, int] = (640, 480)
) -> Path:
    """Write an OpenCV calibration file as cv2.calibrateCamera users save it."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", size[0])
    fs.write("image_height", size[1])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", dist)
    fs.release()
    return path


FPS = 15.0
GOP = 15
CFG = default_config()
X = [-0.9, 0.1, 0.05, 0.1]


class Sender:
    """Pushes rendered, marked frames into a CameraStreamer at FPS from a thread."""

    def __init__(self, streamer: CameraStreamer, shape: tuple[int, int] = (480, 640)) -> None:
        self.streamer = streamer
        cam = UnderwaterCamera(CFG, 1)
        grey = cam.render(X, 0)[:, :, 1]
        if grey.shape != shape:
            grey = cv2.resize(grey, (shape[1], shape[0]))
        self.base = np.ascontiguousarray(grey)
        self.sent = 0
        self._run = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            if self._run.is_set():
                self.streamer.push(marked(self.base, self.sent), time.monotonic())
                self.sent += 1
            t_next += 1.0 / FPS
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def start(self) -> Sender:
        self._run.set()
        return self

    def pause(self) -> None:
        self._run.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.streamer.close()


def streamer(rtp_to: tuple[str, ...] | list[str] = (), rtsp: str = "") -> CameraStreamer:
    """Return a 640x480 streamer at FPS with a keyframe every GOP frames."""
    return CameraStreamer(
        640, 480, FPS, gop=GOP, preset="ultrafast", crf=23, rtp_to=rtp_to, rtsp=rtsp
    )


def wait_for(cond: Callable[[], bool], timeout: float = 8.0) -> bool:
    """Return whether ``cond()`` became true within ``timeout`` s (polled every 50 ms)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False
