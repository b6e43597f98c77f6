"""``ForceEpisodeRecorder``: writes force episodes frame by frame, one atomic commit per episode.

The result is a plain LeRobot v3.0 dataset (``LeRobotDataset(repo_id, root=...)`` loads it and
``push_to_hub`` uploads it), written so that another process can read it while it grows:

- **One episode per file.** Each episode gets its own data parquet, episodes-metadata parquet and mp4
  per camera (v3.0 allows any number of files; LeRobot's own writer also starts a new file on resume).
  Files are never appended to, so a reader never sees a file change under it.
- **Atomic commit.** Every file is written to a staging directory and renamed into place, data and
  videos first, ``meta/info.json`` last. ``info.json``'s ``total_episodes`` is the commit point: an
  episode it counts is complete on disk, and nothing it does not count is ever referenced by it.
- **Crash recovery.** A crash (or ``kill -9``) mid-episode loses only that episode. :meth:`open`
  removes whatever an interrupted commit left behind and resumes at the next episode index.

LeRobot's ``DatasetWriter`` keeps one parquet file open across episodes and writes its footer (and the
buffered episode metadata) only at ``finalize()``, so a crash there loses every episode of the session.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
from collections.abc import Mapping
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import datasets
import numpy as np
import pandas as pd
import pyarrow as pa
import torch
from lerobot.configs import VideoEncoderConfig, rgb_encoder_defaults
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features, validate_frame
from lerobot.datasets.io_utils import embed_images
from lerobot.datasets.utils import (
    DEFAULT_EPISODES_PATH,
    DEFAULT_IMAGE_PATH,
    DEFAULT_TASKS_PATH,
    INFO_PATH,
    STATS_PATH,
    serialize_dict,
    update_chunk_file_indices,
)
from lerobot.datasets.video_utils import get_video_duration_in_s, get_video_info
from lerobot.utils.utils import SuppressProgressBars, flatten_dict

from lerobot_lift.data import fsutil
from lerobot_lift.data.integrity import check_readable
from lerobot_lift.data.recovery import INTENT_FILE, recover
from lerobot_lift.data.schema import check_repo_id, feature_problems, with_wrench_info
from lerobot_lift.data.stats import aggregate_episode_stats, episode_stats
from lerobot_lift.data.validation import (
    LIFTDatasetError,
    flag_problems,
    nonfinite_problems,
    wrench_problems,
)
from lerobot_lift.data.video import EpisodeVideoWriter
from lerobot_lift.keys import DEFAULT_WRENCH_FRAME, HAS_FORCE, INTERVENTION, OBS_WRENCH

logger = logging.getLogger(__name__)

# Per-episode ``info`` (e.g. {"reason": "time_limit"}) is stored as JSON in this episodes-metadata column.
EPISODE_INFO_COLUMN = "lift/info"
# Smaller frames make SVT-AV1 raise SIGFPE (observed at 24x24, fine at 28x28 and up).
MIN_SVTAV1_SIZE = 32


def episode_info(meta_or_dataset, episode_index: int) -> dict[str, Any]:
    """The ``info`` dict stored by :meth:`ForceEpisodeRecorder.save_episode` for an episode."""
    meta = getattr(meta_or_dataset, "meta", meta_or_dataset)
    row = meta.episodes[int(episode_index)]
    raw = row.get(EPISODE_INFO_COLUMN)
    return json.loads(raw) if raw else {}


def _next_file(chunk_file: tuple[int, int] | None, chunks_size: int) -> tuple[int, int]:
    if chunk_file is None:
        return 0, 0
    return update_chunk_file_indices(chunk_file[0], chunk_file[1], chunks_size)


@dataclass
class _StagedEpisode:
    """An episode ready to be committed: where it goes and what is written."""

    index: int
    from_index: int  # its first frame's dataset index
    length: int
    tasks: list[str]
    buffer: dict[str, Any]
    stats: dict[str, Any]
    videos: dict[str, tuple[Path, dict]]  # camera key -> (staged mp4, its stats)


class ForceEpisodeRecorder:
    """Record LIFT episodes into a LeRobot v3.0 dataset, crash-safely and readable while it grows.

    Use :meth:`create` for a new dataset and :meth:`open` to append to an existing one (after a restart
    or a crash). Only one recorder may write a dataset at a time (an OS lock enforces it); any number
    of processes may read it meanwhile.

    Example::

        rec = ForceEpisodeRecorder.create("me/d_f", root, fps=10, features=lift_schema(...),
                                          robot_type="flexiv", sensor_rate_hz=1000)
        for obs in episode:
            rec.add_frame({**obs, "task": "insert the book"})
        rec.save_episode({"reason": "time_limit"})
        rec.finalize()
    """

    def __init__(self, meta: LeRobotDatasetMetadata, lock: fsutil.WriterLock, **options: Any):
        """Use :meth:`create` or :meth:`open`."""
        self.meta = meta
        self._lock = lock
        self._video_encoder: VideoEncoderConfig = options.get("video_encoder") or rgb_encoder_defaults()
        self._encoder_threads: int | None = options.get("encoder_threads")
        self._durable: bool = options.get("durable", True)
        self._images = fsutil.ImageFiles(options.get("image_writer_threads", 4))
        self._videos = EpisodeVideoWriter(meta.fps, self._video_encoder, self._encoder_threads)
        self._check_encoder()
        self._next_files = self._scan_next_files()
        self._finalized = False
        self._reset_buffer()

    # ----- Construction -------------------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        repo_id: str,
        root: str | Path,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        wrench_frame: str = DEFAULT_WRENCH_FRAME,
        sensor_rate_hz: float | None = None,
        use_videos: bool | None = None,
        *,
        video_encoder: VideoEncoderConfig | None = None,
        encoder_threads: int | None = None,
        image_writer_threads: int = 4,
        chunks_size: int | None = None,
        durable: bool = True,
    ) -> ForceEpisodeRecorder:
        """Create a new, empty LIFT dataset at ``root`` (which must not exist yet).

        Args:
            features: a LIFT features dict, e.g. from :func:`~lerobot_lift.data.schema.lift_schema`.
            wrench_frame / sensor_rate_hz: recorded in the wrench feature's ``info`` (the frame the
                wrench is expressed in and the raw sensor rate it was downsampled from to ``fps``).
            use_videos: store cameras as mp4 (``True``) or png in parquet (``False``); ``None`` keeps
                what ``features`` says.
            video_encoder: LeRobot video encoder settings (default: LeRobot's RGB defaults).
            image_writer_threads: threads writing camera frames in the background (0: synchronous).
            durable: fsync every file before it is published (survives power loss, not only crashes).
        """
        check_repo_id(repo_id)
        problems = feature_problems(features)
        if problems:
            raise LIFTDatasetError("Cannot record: " + "; ".join(problems))
        features = with_wrench_info(features, wrench_frame, sensor_rate_hz)
        if use_videos is None:
            use_videos = any(ft["dtype"] == "video" for ft in features.values())
        for ft in features.values():
            if ft["dtype"] in ("image", "video"):
                ft["dtype"] = "video" if use_videos else "image"
        root = Path(root)
        if root.exists() and any(root.iterdir()):
            raise FileExistsError(f"{root} already exists and is not empty; use ForceEpisodeRecorder.open()")
        if root.exists():
            root.rmdir()
        # LeRobot makes the directory (exist_ok=False: of two creators one wins), then its lock is taken.
        meta = LeRobotDatasetMetadata.create(
            repo_id=repo_id,
            fps=fps,
            features=features,
            robot_type=robot_type,
            root=root,
            use_videos=use_videos,
            chunks_size=chunks_size,
        )
        lock = fsutil.WriterLock(root)
        lock.acquire()
        try:
            # Rewrite atomically: LeRobot's create() writes info.json in place.
            fsutil.write_json(root, root / INFO_PATH, meta.info.to_dict(), durable)
        except BaseException:
            lock.release()
            raise
        return cls(
            meta,
            lock,
            video_encoder=video_encoder,
            encoder_threads=encoder_threads,
            image_writer_threads=image_writer_threads,
            durable=durable,
        )

    @classmethod
    def open(
        cls,
        root: str | Path,
        repo_id: str | None = None,
        *,
        video_encoder: VideoEncoderConfig | None = None,
        encoder_threads: int | None = None,
        image_writer_threads: int = 4,
        durable: bool = True,
    ) -> ForceEpisodeRecorder:
        """Open an existing local dataset to append episodes, recovering from an interrupted writer.

        Everything an interrupted ``save_episode`` or an unsaved episode left behind is removed; the
        episodes ``meta/info.json`` counts are kept, and recording resumes at the next index.
        """
        root = Path(root)
        if not (root / INFO_PATH).is_file():
            raise FileNotFoundError(f"No LeRobot dataset at {root} (missing {INFO_PATH})")
        lock = fsutil.WriterLock(root)
        lock.acquire()
        try:
            check_readable(root)  # appending after a damaged committed file would bury it
            recover(root, durable=durable)
            meta = LeRobotDatasetMetadata(repo_id or root.name, root=root)
            problems = feature_problems(meta.features)
            if problems:
                raise LIFTDatasetError(f"Cannot record into {root}: " + "; ".join(problems))
        except BaseException:
            lock.release()
            raise
        return cls(
            meta,
            lock,
            video_encoder=video_encoder,
            encoder_threads=encoder_threads,
            image_writer_threads=image_writer_threads,
            durable=durable,
        )

    def _check_encoder(self) -> None:
        if self._video_encoder.vcodec != "libsvtav1":
            return
        for key in self.meta.video_keys:
            h, w = self.meta.features[key]["shape"][:2]
            if min(h, w) < MIN_SVTAV1_SIZE:
                # SVT-AV1 kills the whole process with SIGFPE on such frames; fail with a message instead.
                raise ValueError(
                    f"camera {key!r} is {h}x{w}: SVT-AV1 (LeRobot's default codec) crashes on frames smaller "
                    f"than {MIN_SVTAV1_SIZE}x{MIN_SVTAV1_SIZE}. Use use_videos=False or another codec, e.g. "
                    "video_encoder=RGBEncoderConfig(vcodec='h264')."
                )

    def _scan_next_files(self) -> dict[str, tuple[int, int]]:
        """File indices for the next episode: one past the last committed episode's, per file kind."""
        kinds = ["data", "meta/episodes", *(f"videos/{k}" for k in self.meta.video_keys)]
        last: dict[str, tuple[int, int] | None] = dict.fromkeys(kinds)
        if self.meta.total_episodes > 0:
            row = self.meta.episodes[self.meta.total_episodes - 1]
            for kind in kinds:
                if f"{kind}/chunk_index" in row:
                    last[kind] = (int(row[f"{kind}/chunk_index"]), int(row[f"{kind}/file_index"]))
        return {kind: _next_file(last[kind], self.meta.chunks_size) for kind in kinds}

    # ----- Public state -------------------------------------------------------------------------------

    @property
    def root(self) -> Path:
        return Path(self.meta.root)

    @property
    def repo_id(self) -> str:
        return self.meta.repo_id

    @property
    def fps(self) -> int:
        return self.meta.fps

    @property
    def features(self) -> dict[str, dict]:
        return self.meta.features

    @property
    def num_episodes(self) -> int:
        """Committed episodes."""
        return self.meta.total_episodes

    @property
    def num_frames(self) -> int:
        """Committed frames."""
        return self.meta.total_frames

    @property
    def pending_frames(self) -> int:
        """Frames added to the current, not yet saved, episode."""
        return self._size

    # ----- Recording ----------------------------------------------------------------------------------

    def _reset_buffer(self) -> None:
        self._size = 0
        # Unique names, so a file of an abandoned attempt can never be taken for this episode's.
        self._video_paths = {
            key: fsutil.staging_path(self.root, f"{key}.mp4") for key in self.meta.video_keys
        }
        self._encoded: dict[str, tuple[Path, dict]] | None = None
        self._tasks: list[str] = []
        self._columns: dict[str, list] = {
            key: [] for key, ft in self.meta.features.items() if key not in ("index", "episode_index")
        }

    def _image_path(self, key: str, frame_index: int) -> Path:
        return self.root / DEFAULT_IMAGE_PATH.format(
            image_key=key, episode_index=self.meta.total_episodes, frame_index=frame_index
        )

    def _coerce(self, frame: Mapping[str, Any]) -> dict[str, Any]:
        """Torch tensors and Python scalars to numpy, with the feature's dtype (shape is validated)."""
        out: dict[str, Any] = {}
        for key, value in frame.items():
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu().numpy()
            ft = self.meta.features.get(key)
            if ft is not None and ft["dtype"] not in ("image", "video", "string", "language"):
                arr = np.asarray(value)
                if arr.shape == () and tuple(ft["shape"]) == (1,):
                    arr = arr.reshape(1)
                if arr.shape == tuple(ft["shape"]) and np.can_cast(arr.dtype, ft["dtype"], "same_kind"):
                    arr = arr.astype(ft["dtype"], copy=False)
                value = arr
            out[key] = value
        return out

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """Add one frame (every feature key, plus ``"task"``) to the current episode.

        Raises ``ValueError`` naming the key for a missing/extra key, a wrong dtype or shape, a NaN/Inf
        state, action or other float feature, a ``has_force``/``intervention`` that is not 0/1, a
        NaN/Inf wrench with ``has_force`` = 1, or a nonzero wrench with ``has_force`` = 0 (store the
        zero placeholder).
        """
        if self._finalized:
            raise RuntimeError("This recorder has been finalized; open a new one to record more episodes.")
        # A frame whose image could not be written (a full disk) raises here, before this frame is added.
        self._images.check()
        frame = self._coerce(frame)
        validate_frame(frame, self.meta.features)
        task = frame.pop("task")
        if not isinstance(task, str):
            raise ValueError(f"'task' must be a string, got {type(task).__name__}")
        if not task.strip():  # the policy's prompt: an empty one trains on no instruction
            raise ValueError(
                "'task' is empty; every frame needs the task's instruction, e.g. 'insert the book'"
            )
        where = f"frame {self._size} of episode {self.meta.total_episodes}"
        problems = nonfinite_problems(frame, self.meta.features)
        problems += flag_problems(HAS_FORCE, frame[HAS_FORCE]) + flag_problems(
            INTERVENTION, frame[INTERVENTION]
        )
        problems += wrench_problems(frame[OBS_WRENCH][None], frame[HAS_FORCE])
        if problems:
            raise ValueError(f"Invalid {where}: " + "; ".join(problems))

        frame_index = self._size
        row: dict[str, Any] = {}
        # Images first: a write that fails at once (synchronous writer) leaves nothing of this frame added.
        for key in self.meta.image_keys:
            path = self._image_path(key, frame_index)
            if frame_index == 0:
                if path.parent.exists():  # leftovers of a discarded attempt at this index
                    shutil.rmtree(path.parent)
                path.parent.mkdir(parents=True, exist_ok=True)
            # LeRobot's compression level for pngs kept in the parquet files.
            self._images.save(frame[key], path, 6, f"{where}, camera {key!r}")
            row[key] = str(path)
        for key, value in frame.items():
            ft = self.meta.features[key]
            if ft["dtype"] == "video":
                # Encoded while recording (no png round trip); the file is staged until the commit.
                self._videos.feed(key, np.asarray(value), self._video_paths[key])
            elif ft["dtype"] != "image":
                # A copy: callers often reuse one buffer per sensor across frames.
                row[key] = np.array(value, copy=True)
        for key, value in row.items():
            self._columns[key].append(value)
        self._columns["frame_index"].append(frame_index)
        self._columns["timestamp"].append(frame_index / self.meta.fps)
        self._tasks.append(task)
        self._size += 1

    def discard_episode(self) -> None:
        """Drop the frames added since the last :meth:`save_episode`."""
        self._videos.cancel()
        for path, _stats in (self._encoded or {}).values():
            path.unlink(missing_ok=True)
        self._images.cancel()
        self._delete_staged_images()
        self._reset_buffer()

    def save_episode(self, info: Mapping[str, Any] | None = None) -> int:
        """Commit the current episode; return its index.

        When this returns, the episode is on disk and visible to any reader; if the process dies
        before, the episode is absent and nothing else changes. ``info`` (JSON-serialisable, e.g.
        ``{"reason": "time_limit"}``) is stored with the episode; read it with :func:`episode_info`.
        """
        if self._finalized:
            raise RuntimeError("This recorder has been finalized; open a new one to record more episodes.")
        if self._size == 0:
            raise ValueError("No frames to save: call add_frame() before save_episode()")
        try:
            info_json = json.dumps(dict(info or {}), sort_keys=True, allow_nan=False)
        except TypeError as e:
            raise TypeError(f"save_episode(info=...) must be JSON-serialisable: {e}") from e
        except ValueError as e:  # NaN or Inf: JSON has no such number, and no reader would parse it
            raise ValueError(
                f"save_episode(info=...) holds a non-finite number ({e}): {dict(info or {})}"
            ) from e
        self._wait_images()
        episode = self._stage_episode()
        # Until info.json counts the episode, recover() removes whatever of it reached the disk.
        fsutil.write_json(
            self.root, fsutil.staging_dir(self.root) / INTENT_FILE, {"episode_index": episode.index}
        )
        files = dict(self._next_files)
        location, video_info = self._publish_episode_files(episode, files)
        self._publish_episode_metadata(episode, files, location, info_json)
        stats = self._publish_stats(episode)
        self._commit(episode, stats, video_info)
        self._next_files = {kind: _next_file(cf, self.meta.chunks_size) for kind, cf in files.items()}
        (fsutil.staging_dir(self.root) / INTENT_FILE).unlink(missing_ok=True)
        self._delete_staged_images(episode.index)
        self._reset_buffer()
        return episode.index

    def _stage_episode(self) -> _StagedEpisode:
        """The buffered episode with its index, stats and encoded videos, nothing written yet."""
        meta = self.meta
        ep_index, from_index = meta.total_episodes, meta.total_frames
        tasks = list(dict.fromkeys(self._tasks))
        self._register_tasks(tasks)
        buffer = self._episode_buffer(ep_index, from_index)
        stats = episode_stats(buffer, meta.features)
        if self._encoded is None:  # kept, so that a save_episode that failed later can be retried
            self._encoded = self._videos.finish()
        for key, (_path, video_stats) in self._encoded.items():
            stats[key] = video_stats
        return _StagedEpisode(ep_index, from_index, self._size, tasks, buffer, stats, self._encoded)

    def _publish_episode_files(
        self, episode: _StagedEpisode, files: Mapping[str, tuple[int, int]]
    ) -> tuple[dict[str, Any], dict[str, dict]]:
        """Data parquet and videos into place; their location in the episodes metadata, and the
        video info to record for videos that have none yet."""
        meta = self.meta
        data_path = self.root / meta.data_path.format(
            chunk_index=files["data"][0], file_index=files["data"][1]
        )
        fsutil.write_parquet(self.root, data_path, self._data_table(episode.buffer), self._durable)
        location: dict[str, Any] = {
            "data/chunk_index": files["data"][0],
            "data/file_index": files["data"][1],
            "dataset_from_index": episode.from_index,
            "dataset_to_index": episode.from_index + episode.length,
        }
        video_info = {}
        for key in meta.video_keys:
            chunk, file = files[f"videos/{key}"]
            location.update(self._publish_video(key, episode.videos[key][0], chunk, file))
            if not (meta.features[key].get("info") or {}).get("video.codec"):
                video_path = self.root / meta.video_path.format(
                    video_key=key, chunk_index=chunk, file_index=file
                )
                video_info[key] = get_video_info(video_path, video_encoder=self._video_encoder)
        return location, video_info

    def _publish_episode_metadata(
        self,
        episode: _StagedEpisode,
        files: Mapping[str, tuple[int, int]],
        location: Mapping[str, Any],
        info_json: str,
    ) -> None:
        """The episode's own episodes-metadata file, and the tasks file when it has new tasks."""
        meta = self.meta
        row = {
            "episode_index": episode.index,
            "tasks": episode.tasks,
            "length": episode.length,
            **location,
        }
        row.update(flatten_dict({"stats": episode.stats}))
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = files["meta/episodes"]
        row[EPISODE_INFO_COLUMN] = info_json
        meta_path = self.root / DEFAULT_EPISODES_PATH.format(
            chunk_index=files["meta/episodes"][0], file_index=files["meta/episodes"][1]
        )
        fsutil.write_parquet(self.root, meta_path, _episode_row_table(row), self._durable)
        if len(meta.tasks) > meta.info.total_tasks:  # tasks not on disk yet (this or a failed save)
            fsutil.write_parquet(
                self.root, self.root / DEFAULT_TASKS_PATH, pa.Table.from_pandas(meta.tasks), self._durable
            )

    def _publish_stats(self, episode: _StagedEpisode) -> dict[str, Any]:
        """stats.json with the episode folded in; returns the new dataset stats."""
        meta = self.meta
        stats = aggregate_episode_stats([meta.stats, episode.stats] if meta.stats else [episode.stats])
        fsutil.write_json(self.root, self.root / STATS_PATH, serialize_dict(stats), self._durable)
        return stats

    def _commit(self, episode: _StagedEpisode, stats: dict[str, Any], video_info: Mapping[str, dict]) -> None:
        """The commit point: readers count episodes from info.json."""
        meta = self.meta
        info_obj = deepcopy(meta.info)
        info_obj.total_episodes = episode.index + 1
        info_obj.total_frames = episode.from_index + episode.length
        info_obj.total_tasks = len(meta.tasks)
        info_obj.splits = {"train": f"0:{info_obj.total_episodes}"}
        for key, vinfo in video_info.items():
            info_obj.features[key]["info"] = {**(info_obj.features[key].get("info") or {}), **vinfo}
        fsutil.write_json(self.root, self.root / INFO_PATH, info_obj.to_dict(), self._durable)
        meta.info = info_obj
        meta.stats = stats

    def _register_tasks(self, tasks: list[str]) -> None:
        meta = self.meta
        if meta.tasks is None:
            meta.tasks = pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task"))
            return
        for task in tasks:
            if task not in meta.tasks.index:
                meta.tasks.loc[task] = len(meta.tasks)

    def _episode_buffer(self, ep_index: int, from_index: int) -> dict[str, Any]:
        """The episode as LeRobot's episode buffer: stacked arrays, image paths for cameras."""
        length = self._size
        buffer: dict[str, Any] = {}
        for key, ft in self.meta.features.items():
            if key == "index":
                buffer[key] = np.arange(from_index, from_index + length, dtype=np.int64)
            elif key == "episode_index":
                buffer[key] = np.full(length, ep_index, dtype=np.int64)
            elif key == "task_index":
                buffer[key] = np.array([self.meta.get_task_index(t) for t in self._tasks], dtype=np.int64)
            elif ft["dtype"] == "video":
                continue  # encoded while recording; its stats come from the encoder
            elif ft["dtype"] == "image":
                buffer[key] = list(self._columns[key])
            else:
                values = np.stack([np.asarray(v) for v in self._columns[key]])
                if tuple(ft["shape"]) == (1,):
                    values = values.reshape(length)
                buffer[key] = values.astype(ft["dtype"], copy=False)
        return buffer

    def _data_table(self, buffer: Mapping[str, Any]) -> pa.Table:
        hf_features = get_hf_features_from_features(self.meta.features)
        with SuppressProgressBars():
            ep_dataset = datasets.Dataset.from_dict({k: buffer[k] for k in hf_features}, features=hf_features)
            if self.meta.image_keys:
                ep_dataset = embed_images(ep_dataset)
        return ep_dataset.with_format("arrow")[:]

    def _publish_video(self, key: str, tmp: Path, chunk: int, file: int) -> dict[str, Any]:
        duration = float(get_video_duration_in_s(tmp))
        dst = self.root / self.meta.video_path.format(video_key=key, chunk_index=chunk, file_index=file)
        fsutil.publish(tmp, dst, self._durable)
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": 0.0,
            f"videos/{key}/to_timestamp": duration,
        }

    def _wait_images(self) -> None:
        self._images.wait()

    def _delete_staged_images(self, ep_index: int | None = None) -> None:
        ep_index = self.meta.total_episodes if ep_index is None else ep_index
        for key in self.meta.camera_keys:
            path = self.root / DEFAULT_IMAGE_PATH.format(image_key=key, episode_index=ep_index, frame_index=0)
            shutil.rmtree(path.parent, ignore_errors=True)
            with contextlib.suppress(OSError):  # only if empty: other episodes may be staged there
                path.parent.parent.rmdir()

    # ----- Teardown -----------------------------------------------------------------------------------

    def finalize(self) -> None:
        """Stop the background writers and release the dataset. Idempotent.

        Every saved episode is already complete on disk; frames of an unsaved episode are discarded
        (with a warning).
        """
        if self._finalized:
            return
        if self._size > 0:
            logger.warning(
                f"Discarding {self._size} unsaved frame(s) at finalize(); call save_episode() first."
            )
            self.discard_episode()
        self._images.stop()
        shutil.rmtree(self.root / fsutil.STAGING_DIR, ignore_errors=True)
        self._lock.release()
        self._finalized = True

    def __enter__(self) -> ForceEpisodeRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.finalize()

    def __del__(self):
        # Interpreter shutdown may have torn down what finalize() needs; the OS drops the lock anyway.
        with contextlib.suppress(Exception):
            self.finalize()


def _episode_row_table(row: Mapping[str, Any]) -> pa.Table:
    """One episodes-metadata row, typed the way LeRobot's metadata writer types it."""
    columns = {}
    for key, value in row.items():
        columns[key] = [value.tolist() if isinstance(value, np.ndarray) else value]
    return pa.Table.from_pydict(columns)


__all__ = ["EPISODE_INFO_COLUMN", "ForceEpisodeRecorder", "episode_info"]
