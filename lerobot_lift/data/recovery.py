"""Recovery of a dataset whose writer was interrupted: ``meta/info.json`` is the source of truth.

:class:`~lerobot_lift.data.recorder.ForceEpisodeRecorder` commits an episode by rewriting ``info.json``
last, after writing :data:`INTENT_FILE` into its staging directory; :func:`recover` removes every file an
interrupted commit or an unsaved episode left behind and, when a commit was interrupted, recomputes the
dataset stats from the committed episodes' own.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
from lerobot.datasets.io_utils import load_info, load_stats
from lerobot.datasets.utils import STATS_PATH, serialize_dict
from lerobot.utils.utils import unflatten_dict

from lerobot_lift.data import fsutil
from lerobot_lift.data.stats import aggregate_episode_stats

logger = logging.getLogger(__name__)

# Written to the staging directory when an episode's commit starts, removed when it is done.
INTENT_FILE = "commit-intent.json"


def _chunk_file_of(path: Path) -> tuple[int, int]:
    # ".../chunk-003/file-017.parquet" -> (3, 17)
    return int(path.parent.name.split("-")[1]), int(path.stem.split("-")[1])


def _files(directory: Path, suffix: str) -> list[Path]:
    return sorted(directory.glob(f"*/*{suffix}"))


def recover(root: str | Path, durable: bool = True) -> list[Path]:
    """Remove what an interrupted writer left in ``root``; return the removed files.

    ``meta/info.json`` is the source of truth: data, video and episodes-metadata files past the last
    episode it counts are deleted, staged frames are dropped and, if a commit was interrupted, the
    dataset stats are recomputed from the committed episodes' stats. Safe to call on a clean dataset.
    """
    root = Path(root)
    info = load_info(root)
    committed = info.total_episodes
    removed: list[Path] = []
    interrupted = (root / fsutil.STAGING_DIR / INTENT_FILE).exists()

    # The last committed episode's row names the last file of each kind that is in use.
    last_row: dict[str, Any] | None = None
    for path in reversed(_files(root / "meta/episodes", ".parquet")):
        episodes = pq.read_table(path, columns=["episode_index"]).column("episode_index").to_numpy()
        if len(episodes) and episodes.min() >= committed:
            path.unlink()
            removed.append(path)
            continue
        if len(episodes) and episodes.max() >= committed:
            logger.warning(f"{path} holds episodes past the {committed} committed ones; leaving it as is.")
        table = pq.read_table(path)
        rows = table.filter(pc.less(table.column("episode_index"), committed))
        if len(rows):
            last_row = {k: v[0] for k, v in rows.slice(len(rows) - 1).to_pydict().items()}
        break

    def sweep(directory: Path, suffix: str, last: tuple[int, int] | None) -> None:
        for path in _files(directory, suffix):
            if last is None or _chunk_file_of(path) > last:
                path.unlink()
                removed.append(path)

    def last_of(kind: str) -> tuple[int, int] | None:
        if last_row is None or f"{kind}/chunk_index" not in last_row:
            return None
        return int(last_row[f"{kind}/chunk_index"]), int(last_row[f"{kind}/file_index"])

    sweep(root / "data", ".parquet", last_of("data"))
    for key, ft in info.features.items():
        if ft["dtype"] == "video":
            sweep(root / "videos" / key, ".mp4", last_of(f"videos/{key}"))

    # Frames staged by an episode that was never saved.
    for key, ft in info.features.items():
        if ft["dtype"] in ("image", "video"):
            shutil.rmtree(root / "images" / key, ignore_errors=True)

    if interrupted or removed:
        rewrite_stats(root, committed, durable)
    shutil.rmtree(root / fsutil.STAGING_DIR, ignore_errors=True)
    if removed:
        logger.warning(f"Recovered {root}: removed {len(removed)} file(s) of an interrupted episode commit.")
    return removed


def rewrite_stats(root: Path, committed: int, durable: bool) -> None:
    """stats.json from the committed episodes' own stats (a crash may have left it one episode ahead)."""
    per_episode = []
    for path in _files(root / "meta/episodes", ".parquet"):
        table = pq.read_table(path)
        stat_cols = [c for c in table.column_names if c.startswith("stats/")]
        for row in table.select(["episode_index", *stat_cols]).to_pylist():
            if row.pop("episode_index") < committed:
                flat = {k.removeprefix("stats/"): np.asarray(v) for k, v in row.items() if v is not None}
                per_episode.append(unflatten_dict(flat))
    if per_episode:
        stats = aggregate_episode_stats(per_episode)
        fsutil.write_json(root, root / STATS_PATH, serialize_dict(stats), durable)
    elif load_stats(root) is not None:
        (root / STATS_PATH).unlink()


__all__ = ["INTENT_FILE", "recover", "rewrite_stats"]
