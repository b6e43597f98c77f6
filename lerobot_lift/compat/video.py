"""The video decoder, chosen once per command: torchcodec where it can load FFmpeg, otherwise pyav, quietly.

Without system FFmpeg, LeRobot's ``lerobot.utils.import_utils.get_safe_default_video_backend`` warns each time
it is called (each dataset, each ``DatasetConfig``), with torchcodec's load errors in the message: with some
torchcodec releases a hundred lines per process. :func:`quiet_video_backend` (called by the project's
commands, not by ``import lerobot_lift``) detects it once, says so in one line, drops LeRobot's repeats of
that warning, and passes the answer on to the processes the command starts (``LIFT_VIDEO_BACKEND``).

The encoder is quieted there too: SVT-AV1 (LeRobot's default codec) prints a 20-line banner per encoder, that
is per episode and camera, unless ``SVT_LOG`` asks for less; the commands keep its errors only, unless the
user set ``SVT_LOG``. And FFmpeg's own log: LeRobot hands it back to FFmpeg's default printer after every video
(``av.logging.restore_default_callback``), which prints at FFmpeg's INFO level, so each episode put a
"[mp4 @ 0x...] Starting second pass: moving the moov atom" line among the progress bars; the commands set
FFmpeg's level to errors (:func:`quiet_ffmpeg`).
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import logging
import os
import sys

# LeRobot's logger and the text of its fallback warning (tests/test_compat.py checks both).
LEROBOT_BACKEND_LOGGER = "lerobot.utils.import_utils"
LEROBOT_FALLBACK_TEXT = "falling back to 'pyav'"  # matched case-insensitively: LeRobot words it two ways
ENV_VAR = "LIFT_VIDEO_BACKEND"  # set by the first process that detects; its children read it
BACKENDS = ("torchcodec", "pyav")
SVT_LOG_VAR, SVT_LOG_ERRORS = "SVT_LOG", "1"  # SVT-AV1's log level: 0 fatal, 1 error, 2 warn, 3 info
INSTALL_HINT = (
    "torchcodec cannot load FFmpeg, so videos are decoded with pyav (slower seeks); for torchcodec install "
    "FFmpeg 4 to 9 (`apt install ffmpeg`, or `conda install -c conda-forge ffmpeg`)"
)


def torchcodec_can_decode() -> bool:
    """Whether torchcodec is installed and finds the FFmpeg libraries (what LeRobot's own check asks)."""
    if importlib.util.find_spec("torchcodec") is None:
        return False
    try:
        core = importlib.import_module("torchcodec._core")
    except (ImportError, OSError, RuntimeError):  # older releases raise here instead
        return False
    return getattr(core, "ffmpeg_major_version", True) is not None


class _DropFallbackWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return LEROBOT_FALLBACK_TEXT not in record.getMessage().lower()


_FILTER = _DropFallbackWarning()


def quiet_ffmpeg() -> bool:
    """FFmpeg's own log level (PyAV's ``set_libav_level``: ``av_log_set_level`` in the library PyAV loaded)
    set to errors: what FFmpeg's default printer, which LeRobot restores after each video, lets through.
    False where PyAV lacks the call (nothing changed)."""
    from lerobot.datasets import video_utils  # the PyAV that LeRobot's encoders use

    av_logging = getattr(getattr(video_utils, "av", None), "logging", None)
    if not hasattr(av_logging, "set_libav_level"):  # PyAV < 14
        return False
    av_logging.set_libav_level(av_logging.ERROR)
    return True


@functools.cache
def quiet_video_backend() -> str:
    """``"torchcodec"`` or ``"pyav"``, detected once (per process tree); a pyav fallback is said in one line."""
    os.environ.setdefault(SVT_LOG_VAR, SVT_LOG_ERRORS)  # read by each SVT-AV1 encoder as it starts
    quiet_ffmpeg()
    inherited = os.environ.get(ENV_VAR)
    backend = inherited if inherited in BACKENDS else ("torchcodec" if torchcodec_can_decode() else "pyav")
    if backend == "pyav":
        logging.getLogger(LEROBOT_BACKEND_LOGGER).addFilter(_FILTER)
        if inherited is None:
            print(f"lerobot_lift: {INSTALL_HINT}", file=sys.stderr)
    os.environ[ENV_VAR] = backend
    return backend
