"""A read view of a LeRobotDataset that another process is appending to (D_f during online DAgger).

:meth:`GrowingLeRobotDataset.refresh` picks up the episodes committed since the last call: it reads
``meta/info.json`` (the writer's commit point, see :mod:`lerobot_lift.data.recorder`), then only the
new episodes' metadata and data files, and appends them to the in-memory LeRobotDataset. Old files are
never read again. Frame indices are stable (episodes are only ever appended), so an index handed out
before a refresh still names the same frame after it.

Item access is LeRobot's own ``LeRobotDataset.__getitem__`` (delta timestamps, padding, video decoding,
image transforms). A copy in a DataLoader worker refreshes itself when asked for a frame it does not
know yet, so workers never need a restart to see new episodes.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import datasets
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from datasets.table import InMemoryTable
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.datasets.io_utils import hf_transform_to_torch, load_info, load_tasks
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, INFO_PATH, update_chunk_file_indices

from lerobot_lift.data.integrity import DamagedDatasetError, check_readable, salvage_command
from lerobot_lift.data.validation import LIFTDatasetError, data_problems

logger = logging.getLogger(__name__)


def _typed(table: pa.Table, features: datasets.Features) -> datasets.Dataset:
    table = table.select(list(features)).cast(features.arrow_schema)
    return datasets.Dataset(InMemoryTable(table), info=datasets.DatasetInfo(features=features))


def _as_float(feature: Any) -> Any:
    """``feature`` with its integer leaves made float64 (a stats column written as int by an older writer)."""
    if isinstance(feature, datasets.Value):
        return datasets.Value("float64") if pa.types.is_integer(feature.pa_type) else feature
    if isinstance(feature, (datasets.List, datasets.LargeList)):
        return type(feature)(_as_float(feature.feature), length=getattr(feature, "length", -1))
    if isinstance(feature, datasets.Sequence):
        return datasets.Sequence(_as_float(feature.feature), length=feature.length)
    return feature


def _unify_stats(features: datasets.Features, rows: pa.Table) -> datasets.Features:
    """Episodes-metadata features that also hold ``rows``: a ``stats/`` column that one side stored as
    integers and the other as floats (a one-frame episode of a D_f written before that fix) is float64."""
    unified = dict(features)
    for name, feature in features.items():
        if not name.startswith("stats/") or name not in rows.column_names:
            continue
        have = datasets.Features({name: feature}).arrow_schema.field(name).type
        if have != rows.schema.field(name).type:
            unified[name] = _as_float(feature)
    return datasets.Features(unified)


def _read(root: Path, path: Path, first: int, end: int) -> pa.Table:
    """Rows of episodes [first, end) of a committed parquet file of ``root``; an unreadable file is named."""
    try:
        return pq.read_table(path, filters=[("episode_index", ">=", first), ("episode_index", "<", end)])
    except (OSError, pa.ArrowException) as e:
        raise DamagedDatasetError(
            f"{path} cannot be read ({e!r}): the growing dataset stops at the episodes before it; "
            f"keep the readable ones with: {salvage_command(root)}"
        ) from e


def _bounds(episodes: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """(dataset_from_index, dataset_to_index) columns of episodes-metadata rows."""
    start, end = (
        episodes.column(c).to_numpy().astype(np.int64) for c in ("dataset_from_index", "dataset_to_index")
    )
    return start, end


class GrowingLeRobotDataset(torch.utils.data.Dataset):
    """A ``LeRobotDataset`` over a local dataset that grows while it is read.

    It may start empty (zero episodes): it then has length 0 until :meth:`refresh` finds episodes.
    Construction arguments are ``LeRobotDataset``'s; every episode is used (no filter).
    """

    def __init__(
        self,
        repo_id: str,
        root: str | Path,
        *,
        delta_timestamps: dict[str, list[float]] | None = None,
        image_transforms: Callable | None = None,
        video_backend: str | None = None,
        return_uint8: bool = False,
        tolerance_s: float = 1e-4,
        validate: bool = True,
    ):
        self.repo_id = repo_id
        self.root = Path(root)
        if not (self.root / INFO_PATH).is_file():
            raise FileNotFoundError(
                f"No dataset at {self.root} (missing {INFO_PATH}). A growing dataset must exist locally; "
                "create it first, e.g. with ForceEpisodeRecorder.create()."
            )
        self._ds_kwargs: dict[str, Any] = {
            "delta_timestamps": delta_timestamps,
            "image_transforms": image_transforms,
            "video_backend": video_backend,
            "return_uint8": return_uint8,
            "tolerance_s": tolerance_s,
        }
        self.delta_timestamps = delta_timestamps
        self._validate = validate
        self._dataset: LeRobotDataset | None = None
        self._meta = LeRobotDatasetMetadata(repo_id, root=self.root)
        self._info_stamp: tuple[int, int, int] | None = None
        self._episode_from = np.empty(0, dtype=np.int64)
        self._episode_to = np.empty(0, dtype=np.int64)
        self._hf_features = get_hf_features_from_features(self._meta.features)
        self.refresh()

    # ----- LeRobotDataset-like surface ----------------------------------------------------------------

    @property
    def meta(self) -> LeRobotDatasetMetadata:
        return self._dataset.meta if self._dataset is not None else self._meta

    @property
    def fps(self) -> int:
        return self.meta.fps

    @property
    def features(self) -> dict[str, dict]:
        return self.meta.features

    @property
    def num_episodes(self) -> int:
        return len(self._episode_from)

    @property
    def num_frames(self) -> int:
        return int(self._episode_to[-1]) if len(self._episode_to) else 0

    @property
    def episodes(self) -> None:
        return None

    @property
    def hf_dataset(self) -> datasets.Dataset | None:
        return self._dataset.hf_dataset if self._dataset is not None else None

    @property
    def episode_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(dataset_from_index, dataset_to_index) of every episode loaded so far."""
        return self._episode_from, self._episode_to

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, idx: int) -> dict:
        if idx >= self.num_frames:
            # A DataLoader worker's copy can lag behind the sampler in the main process.
            self.refresh()
        if not 0 <= idx < self.num_frames:
            raise IndexError(
                f"frame {idx} is out of range: {self.repo_id} has {self.num_frames} committed frames"
            )
        return self._dataset[idx]

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.repo_id!r}, episodes={self.num_episodes}, frames={self.num_frames})"
        )

    # ----- Growth -------------------------------------------------------------------------------------

    def committed_episodes(self) -> int:
        """Episodes committed on disk right now (cheap: one small JSON read, skipped if unchanged)."""
        path = self.root / INFO_PATH
        st = os.stat(path)
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        if stamp != self._info_stamp:
            self._committed = load_info(self.root).total_episodes
            self._info_stamp = stamp
        return self._committed

    def refresh(self, max_episodes: int | None = None) -> int:
        """Load the episodes committed since the last call (at most up to ``max_episodes`` in total).

        Returns the number of new episodes. ``max_episodes`` lets several processes agree on the same
        view (e.g. every rank of a multi-GPU run loads what rank 0 saw).
        """
        target = self.committed_episodes()
        if max_episodes is not None:
            target = min(target, max_episodes)
        have = self.num_episodes
        if target <= have:
            return 0
        if self._dataset is None:
            new_from, new_to = self._load_first(target)
        else:
            new_from, new_to = self._append(have, target)
        self._episode_from = np.concatenate([self._episode_from, new_from])
        self._episode_to = np.concatenate([self._episode_to, new_to])
        logger.debug(f"{self.repo_id}: {target - have} new episode(s), {self.num_frames} frames")
        return target - have

    def _load_first(self, target: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            ds = LeRobotDataset(self.repo_id, root=self.root, **self._ds_kwargs)
        except Exception as e:  # LeRobot's and datasets' errors name no file: say which one is damaged
            check_readable(self.root)
            raise LIFTDatasetError(f"{self.root}: LeRobot cannot open this dataset: {e!r}") from e
        meta = ds.meta
        # The writer may have committed more, or staged the next episode's files, since we read info.json.
        if meta.total_episodes < target:
            target = meta.total_episodes
        if len(meta.episodes) > target:
            meta.episodes = meta.episodes.select(range(target))
        frames = int(meta.episodes[target - 1]["dataset_to_index"])
        meta.info.total_episodes, meta.info.total_frames = target, frames
        hf = ds.hf_dataset
        if len(hf) > frames:
            ds.reader.hf_dataset = hf.select(range(frames))
        index = ds.hf_dataset.with_format("arrow", columns=["index"])[:].column("index").to_numpy()
        if not np.array_equal(index, np.arange(frames)):
            raise LIFTDatasetError(
                f"{self.root}: frames are not stored in index order; cannot grow this dataset"
            )
        self._dataset = ds
        self._check(ds.hf_dataset)
        return _bounds(
            meta.episodes.with_format("arrow", columns=["dataset_from_index", "dataset_to_index"])[:]
        )

    def _new_episode_rows(self, have: int, target: int) -> pa.Table:
        """Episodes-metadata rows [have, target), reading only files from the last known one onwards."""
        meta = self._dataset.meta
        last = meta.episodes[have - 1]
        chunk, file = int(last["meta/episodes/chunk_index"]), int(last["meta/episodes/file_index"])
        tables, found = [], 0
        while found < target - have:
            path = self.root / DEFAULT_EPISODES_PATH.format(chunk_index=chunk, file_index=file)
            if not path.is_file():
                raise LIFTDatasetError(
                    f"{self.root}: info.json counts {target} episodes but {path} is missing"
                )
            table = _read(self.root, path, have, target)
            tables.append(table)
            found += len(table)
            chunk, file = update_chunk_file_indices(chunk, file, meta.chunks_size)
        # "permissive": an older writer stored a one-frame episode's integer stats as int64, the others float64.
        return pa.concat_tables(tables, promote_options="permissive").sort_by("episode_index")

    def _append(self, have: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        ds = self._dataset
        meta = ds.meta
        rows = self._new_episode_rows(have, target)
        if rows.column("episode_index").to_pylist() != list(range(have, target)):
            raise LIFTDatasetError(f"{self.root}: episodes {have}..{target - 1} are not stored contiguously")
        try:
            new_episodes = _typed(rows, meta.episodes.features)
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
            features = _unify_stats(meta.episodes.features, rows)
            meta.episodes = meta.episodes.cast(features)
            new_episodes = _typed(rows, features)

        data_files = dict.fromkeys(
            zip(
                rows.column("data/chunk_index").to_pylist(),
                rows.column("data/file_index").to_pylist(),
                strict=True,
            )
        )
        tables = [
            _read(self.root, self.root / meta.data_path.format(chunk_index=c, file_index=f), have, target)
            for c, f in data_files
        ]
        new_frames = _typed(pa.concat_tables(tables), self._hf_features)
        # The episodes' metadata counts each one's frames; a data file that lacks some (cut, or from
        # another dataset) must be named here, not fail as an index out of range below.
        counted = dict(
            zip(
                rows.column("episode_index").to_pylist(),
                pc.subtract(rows.column("dataset_to_index"), rows.column("dataset_from_index")).to_pylist(),
                strict=True,
            )
        )
        held = Counter(
            new_frames.with_format("arrow", columns=["episode_index"])[:].column("episode_index").to_pylist()
        )
        wrong = {ep: (n, held.get(ep, 0)) for ep, n in counted.items() if held.get(ep, 0) != n}
        if wrong:
            files = [meta.data_path.format(chunk_index=c, file_index=f) for c, f in data_files]
            detail = ", ".join(
                f"episode {ep}: {n} by meta/episodes, {h} in the data" for ep, (n, h) in wrong.items()
            )
            raise LIFTDatasetError(f"{self.root}: frames missing or extra in {files} ({detail})")
        self._check(new_frames)
        expected_start = meta.total_frames
        first_index = new_frames.with_format("arrow", columns=["index"])[:1].column("index")[0].as_py()
        if first_index != expected_start:
            raise LIFTDatasetError(
                f"{self.root}: episode {have} starts at frame {first_index}, expected {expected_start}"
            )

        hf = datasets.concatenate_datasets([ds.hf_dataset.with_format(None), new_frames])
        hf.set_transform(hf_transform_to_torch)
        ds.reader.hf_dataset = hf
        meta.episodes = datasets.concatenate_datasets([meta.episodes, new_episodes])
        meta.info.total_episodes = target
        meta.info.total_frames = int(rows.column("dataset_to_index")[-1].as_py())
        task_indices = set(
            new_frames.with_format("arrow", columns=["task_index"])[:].column("task_index").to_pylist()
        )
        if meta.tasks is None or max(task_indices) >= len(meta.tasks):
            meta.tasks = load_tasks(self.root)
        meta.info.total_tasks = len(meta.tasks)
        return _bounds(rows)

    def _check(self, hf: datasets.Dataset) -> None:
        if not self._validate:
            return
        problems = data_problems(hf)
        if problems:
            raise LIFTDatasetError(
                f"{self.root}: new episodes break the LIFT schema:\n  - " + "\n  - ".join(problems)
            )
