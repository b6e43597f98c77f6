"""Encode an episode's camera frames to mp4 while it is recorded, never dropping a frame.

This drives LeRobot's own per-camera encoder thread (the one behind ``LeRobotDataset``'s
``streaming_encoding``: PyAV encoding that releases the GIL, plus running image stats) with one
difference: when the encoder falls behind, :meth:`EpisodeVideoWriter.feed` waits instead of dropping
the frame, so a saved episode always has every frame it was given. Frames never go through png, and
``save_episode`` only waits for the last few frames to be encoded.
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.configs import VideoEncoderConfig
from lerobot.datasets.compute_stats import get_feature_stats
from lerobot.datasets.video_utils import _CameraEncoderThread

# Frames buffered per camera ahead of its encoder (the back-pressure point).
QUEUE_SIZE = 64


class _Camera:
    def __init__(self, path: Path, fps: int, encoder: VideoEncoderConfig, encoder_threads: int | None):
        self.path = path
        self.frames: queue.Queue = queue.Queue(maxsize=QUEUE_SIZE)
        self.result: queue.Queue = queue.Queue(maxsize=1)
        self.stop = threading.Event()
        self.thread = _CameraEncoderThread(
            path, fps, encoder, self.frames, self.result, self.stop, encoder_threads=encoder_threads
        )
        self.thread.start()
        self.first: np.ndarray | None = None  # for the stats of a one-frame episode

    def error(self) -> str:
        try:
            status, message = self.result.get_nowait()
        except queue.Empty:
            return "the encoder thread stopped"
        return message if status == "error" else "the encoder thread stopped early"


class EpisodeVideoWriter:
    """One episode's worth of mp4 files, one per camera, written in the background."""

    def __init__(self, fps: int, encoder: VideoEncoderConfig, encoder_threads: int | None = None):
        self.fps = fps
        self.encoder = encoder
        self.encoder_threads = encoder_threads
        self._cameras: dict[str, _Camera] = {}

    def feed(self, key: str, frame: Any, path: Path) -> None:
        """Queue ``frame`` (HWC or CHW, uint8 or float in [0, 1]) for camera ``key``'s file ``path``."""
        camera = self._cameras.get(key)
        if camera is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            camera = self._cameras[key] = _Camera(path, self.fps, self.encoder, self.encoder_threads)
        frame = np.array(frame, copy=True)  # callers often reuse one camera buffer for every frame
        if camera.first is None:
            camera.first = frame
        while True:
            if not camera.thread.is_alive():
                raise RuntimeError(f"Video encoding of {key!r} failed: {camera.error()}")
            try:
                camera.frames.put(frame, timeout=1.0)
                return
            except queue.Full:
                continue

    def finish(self) -> dict[str, tuple[Path, dict[str, np.ndarray] | None]]:
        """Flush every camera; return ``{key: (mp4 path, LeRobot-style image stats or None)}``."""
        results = {}
        try:
            for camera in self._cameras.values():
                camera.frames.put(None)
            for key, camera in self._cameras.items():
                camera.thread.join()
                status, stats = camera.result.get()
                if status == "error":
                    raise RuntimeError(f"Video encoding of {key!r} failed: {stats}")
                if stats is None:  # LeRobot's encoder keeps no stats below two frames
                    results[key] = (camera.path, _single_frame_stats(camera.first))
                else:
                    results[key] = (camera.path, _image_stats(stats))
        finally:
            self._cameras.clear()
        return results

    def cancel(self) -> None:
        """Stop every camera's encoder and delete its partial file."""
        for camera in self._cameras.values():
            camera.stop.set()
            while True:  # unblock the thread if it waits on a full queue; it exits on the sentinel
                try:
                    camera.frames.put_nowait(None)
                    break
                except queue.Full:
                    camera.frames.get_nowait()
        for camera in self._cameras.values():
            camera.thread.join()
            camera.path.unlink(missing_ok=True)
        self._cameras.clear()

    @property
    def active(self) -> bool:
        return bool(self._cameras)


def _image_stats(stats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The encoder's per-channel stats in LeRobot's per-episode image layout: (C, 1, 1), in [0, 1]."""
    return {
        k: v if k == "count" else np.squeeze(v.reshape(1, -1, 1, 1) / 255.0, axis=0) for k, v in stats.items()
    }


def _single_frame_stats(frame: np.ndarray) -> dict[str, np.ndarray]:
    """``compute_episode_stats``'s image stats of one frame (HWC or CHW, uint8 or float)."""
    chw = frame if frame.shape[0] in (1, 3) and frame.shape[-1] not in (1, 3) else frame.transpose(2, 0, 1)
    scale = 1.0 if np.issubdtype(chw.dtype, np.floating) else 255.0
    stats = get_feature_stats(chw[None].astype(np.float64) / scale, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v, axis=0) for k, v in stats.items()}
