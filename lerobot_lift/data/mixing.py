"""One dataset over D_v (offline, vision-only) and D_f (online, force, growing).

LeRobot's ``MultiLeRobotDataset`` keeps only the keys every dataset shares, so mixing a vision dataset
with a force dataset would silently drop the wrench. :class:`LIFTMixedDataset` keeps the union: a D_v
without the force keys gets the schema's placeholders (zero wrench, ``has_force`` = 0,
``intervention`` = 0), and every item says where it came from in ``"source"`` (0 = D_v, 1 = D_f).

Index space: ``[0, len(D_v))`` is D_v (its own relative indices), ``len(D_v) + i`` is D_f's frame ``i``.
D_f only grows, so indices stay valid; :meth:`LIFTMixedDataset.refresh_online` loads new episodes.
"""

from __future__ import annotations

import logging
from copy import deepcopy
from typing import Any

import numpy as np
import torch
from lerobot.datasets.compute_stats import aggregate_stats
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.feature_utils import get_delta_indices
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import IMAGENET_STATS

from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.schema import partial_force_problems, placeholder
from lerobot_lift.data.stats import masked_wrench_stats
from lerobot_lift.data.validation import LIFTDatasetError, validate_lift_dataset
from lerobot_lift.keys import (
    FORCE_KEYS,
    HAS_FORCE,
    OBS_WRENCH,
    SOURCE,
    SOURCE_OFFLINE,
    SOURCE_ONLINE,
    WRENCH_DIM,
)

logger = logging.getLogger(__name__)


def _force_columns(ds) -> tuple[np.ndarray, np.ndarray] | None:
    hf = ds.hf_dataset if getattr(ds, "num_frames", 1) else None
    if hf is None or len(hf) == 0 or OBS_WRENCH not in hf.column_names or HAS_FORCE not in hf.column_names:
        return None
    table = hf.with_format("arrow", columns=[OBS_WRENCH, HAS_FORCE])[:]
    wrench = (
        table.column(OBS_WRENCH)
        .combine_chunks()
        .flatten()
        .to_numpy(zero_copy_only=False)
        .reshape(-1, WRENCH_DIM)
    )
    return wrench, table.column(HAS_FORCE).to_numpy(zero_copy_only=False)


def mixed_stats(offline, online, use_imagenet_stats: bool = False) -> dict[str, dict[str, np.ndarray]]:
    """Normalisation stats over both sources, the wrench only over frames with ``has_force`` = 1.

    Every other key is LeRobot's count-weighted ``aggregate_stats`` of the two datasets' stats.
    """
    sources = [ds for ds in (offline, online) if ds.meta.stats and getattr(ds, "num_frames", 1) > 0]
    # lerobot-train's factory may already have put (torch) ImageNet stats into D_v's.
    as_numpy = [
        {k: {s: np.asarray(v) for s, v in st.items()} for k, st in ds.meta.stats.items()} for ds in sources
    ]
    stats = aggregate_stats(as_numpy) if as_numpy else {}
    columns = [c for c in (_force_columns(offline), _force_columns(online)) if c is not None]
    wrench = np.concatenate([w for w, _ in columns]) if columns else np.zeros((0, WRENCH_DIM))
    has_force = np.concatenate([h for _, h in columns]) if columns else np.zeros(0)
    stats[OBS_WRENCH] = masked_wrench_stats(wrench, has_force)
    if use_imagenet_stats:
        meta = offline.meta
        for key in meta.camera_keys:
            if key not in meta.depth_keys:
                stats[key] = {**stats.get(key, {}), **{k: np.asarray(v) for k, v in IMAGENET_STATS.items()}}
    return stats


class MixedDatasetMetadata(LeRobotDatasetMetadata):
    """Metadata of the mix, for the code that reads ``dataset.meta`` (policy factory, training loop).

    Features are the union, stats are :func:`mixed_stats`; everything else (fps, robot type, tasks,
    ``episodes``) is D_v's. It is never written to disk.
    """

    # Its wrench stats are computed from both sources' force frames (mixed_stats), not read from a file a tool
    # may have aggregated: the policy's check of a dataset's wrench stats (check_dataset_force_stats) skips it.
    wrench_stats_from_frames = True

    def __init__(
        self, offline_meta: LeRobotDatasetMetadata, online_meta: LeRobotDatasetMetadata, features, stats
    ):
        # Not LeRobotDatasetMetadata.__init__ (that loads from disk): set what its properties read.
        self.repo_id = f"{offline_meta.repo_id}+{online_meta.repo_id}"
        self.repo_type = "dataset"
        self.root = offline_meta.root
        self._requested_root = offline_meta.root
        self.revision = getattr(offline_meta, "revision", None)
        self.info = deepcopy(offline_meta.info)
        self.info.features = features
        self.info.total_episodes = offline_meta.total_episodes + online_meta.total_episodes
        self.info.total_frames = offline_meta.total_frames + online_meta.total_frames
        self.tasks = offline_meta.tasks
        self.episodes = offline_meta.episodes
        self.stats = stats
        self.online_meta = online_meta
        self._pq_writer = None
        self.latest_episode = None
        self._metadata_buffer: list[dict] = []
        self._metadata_buffer_size = 0
        self._finalized = True


class LIFTMixedDataset(torch.utils.data.Dataset):
    """D_v and a growing D_f as one map-style dataset; see the module docstring.

    Args:
        offline: D_v, a ``LeRobotDataset`` (possibly episode-filtered).
        online: D_f, a :class:`GrowingLeRobotDataset` (possibly still empty).
        use_imagenet_stats: replace camera stats by ImageNet's, as ``lerobot-train`` does.
        validate: run :func:`validate_lift_dataset` on both at construction.
    """

    def __init__(
        self,
        offline: LeRobotDataset,
        online: GrowingLeRobotDataset,
        *,
        use_imagenet_stats: bool = False,
        validate: bool = True,
    ):
        if validate:
            validate_lift_dataset(offline, other=online, allow_missing_force_keys=True)
        # Even unvalidated: filling half a force schema silently corrupts the force labels.
        partial = partial_force_problems(offline.meta.features)
        if partial:
            raise LIFTDatasetError(f"Cannot mix {offline.repo_id}: " + "; ".join(partial))
        self.offline = offline
        self.online = online
        off_ft, on_ft = offline.meta.features, online.meta.features
        self._fill = {key: on_ft[key] for key in FORCE_KEYS if key not in off_ft}
        features = {**deepcopy(off_ft), **{k: deepcopy(on_ft[k]) for k in self._fill}}
        # A camera stored as video in one source and as png in the other decodes to different dtypes
        # (uint8 vs float); such cameras are returned as float in [0, 1] from both.
        self._float_cameras = [
            k
            for k, ft in off_ft.items()
            if ft["dtype"] in ("image", "video") and on_ft.get(k, ft)["dtype"] != ft["dtype"]
        ]
        delta = get_delta_indices(online.delta_timestamps, online.fps) if online.delta_timestamps else {}
        # Cloned into each item (cheap at these sizes), so that no two items share memory.
        self._fill_items = [
            (k, v)
            for key, ft in self._fill.items()
            for k, v in self._placeholder(key, ft, delta.get(key)).items()
        ]
        self._source = {s: torch.tensor(s, dtype=torch.long) for s in (SOURCE_OFFLINE, SOURCE_ONLINE)}
        self.meta = MixedDatasetMetadata(
            offline.meta, online.meta, features, mixed_stats(offline, online, use_imagenet_stats)
        )
        if self._fill:
            logger.info(f"{offline.repo_id} has no {list(self._fill)}: filling the schema placeholders")

    @staticmethod
    def _placeholder(key: str, feature: dict, offsets: list[int] | None) -> dict[str, torch.Tensor]:
        value = torch.from_numpy(placeholder(key, feature))
        if tuple(feature["shape"]) == (1,):
            value = value.reshape(())  # LeRobot returns (1,)-shaped features as scalars
        if offsets is None:
            return {key: value}
        # Stacked like LeRobot's delta_timestamps, and flagged as padding: there is no real frame.
        return {
            key: value.expand(len(offsets), *value.shape).clone(),
            f"{key}_is_pad": torch.ones(len(offsets), dtype=torch.bool),
        }

    # ----- Size and indices ---------------------------------------------------------------------------

    @property
    def num_offline_frames(self) -> int:
        return len(self.offline)

    @property
    def num_online_frames(self) -> int:
        return len(self.online)

    @property
    def online_offset(self) -> int:
        """Index of D_f's frame 0 in this dataset."""
        return len(self.offline)

    @property
    def num_frames(self) -> int:
        return len(self.offline) + len(self.online)

    @property
    def num_episodes(self) -> int:
        return self.offline.num_episodes + self.online.num_episodes

    @property
    def fps(self) -> int:
        return self.offline.fps

    @property
    def features(self) -> dict[str, dict]:
        return self.meta.features

    @property
    def repo_id(self) -> str:
        return self.meta.repo_id

    @property
    def root(self):
        return self.offline.root

    # What lerobot-train reads when it builds (and we replace) its episode sampler.
    @property
    def episodes(self) -> list[int] | None:
        return self.offline.episodes

    @property
    def absolute_to_relative_idx(self) -> dict[int, int] | None:
        return self.offline.absolute_to_relative_idx

    def __len__(self) -> int:
        return self.num_frames

    def refresh_online(self, max_episodes: int | None = None) -> int:
        """Load D_f episodes committed since the last call; returns how many."""
        return self.online.refresh(max_episodes)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        idx = int(idx)
        n_off = len(self.offline)
        if idx < 0:
            raise IndexError(f"negative index {idx}")
        if idx < n_off:
            return self.as_offline_item(self.offline[idx])
        return self._finish(self.online[idx - n_off], SOURCE_ONLINE)

    def as_offline_item(self, item: dict[str, Any]) -> dict[str, Any]:
        """A D_v item (e.g. from a held-out split of D_v) in the mix's format: placeholders, source 0."""
        for key, value in self._fill_items:
            item[key] = value.clone()
        return self._finish(item, SOURCE_OFFLINE)

    def _finish(self, item: dict[str, Any], source: int) -> dict[str, Any]:
        for key in self._float_cameras:
            if item[key].dtype == torch.uint8:
                item[key] = item[key].to(torch.float32) / 255.0
        item[SOURCE] = self._source[source].clone()
        return item

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(offline={self.offline.repo_id!r} [{self.num_offline_frames} frames], "
            f"online={self.online.repo_id!r} [{self.num_online_frames} frames])"
        )
