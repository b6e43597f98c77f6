"""Make a LeRobot-edited dataset LIFT's again: ``python -m lerobot_lift.data.repair --root=<dataset>``.

Two things LeRobot 0.7.1's ``lerobot-edit-dataset`` leaves wrong on a LIFT dataset:

* **The wrench statistics.** ``merge`` and ``recompute_stats`` aggregate the wrench over every frame, the zero
  placeholders of vision-only frames included; a LIFT dataset's are its force frames' only
  (:mod:`lerobot_lift.force_stats`). They are recomputed here from the data files (the frames with
  ``has_force`` = 1); every other feature's statistics are kept.
* **The episodes table's own file index.** ``merge`` concatenates a source's episodes files into one but numbers
  each row as if its file had stayed apart (``meta/episodes/file_index`` past the last file), so a later
  ``split`` or ``delete_episodes`` of the merged dataset fails on a missing file. The recorder writes one file
  per episode, so every merged D_f has this. Each row is pointed at the file that holds it.

``split`` and ``delete_episodes`` keep each episode's own statistics but aggregate the dataset's the same way,
so a part that keeps both vision-only and force episodes needs the first repair too. Every rewrite is atomic
(a kill leaves the old file or the new one).
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.utils import STATS_PATH, serialize_dict

from lerobot_lift.data import fsutil
from lerobot_lift.data.integrity import check_local
from lerobot_lift.force_stats import masked_wrench_stats, wrench_stats_differences
from lerobot_lift.keys import HAS_FORCE, OBS_WRENCH, WRENCH_DIM
from lerobot_lift.threads import pin_threads

_EPISODES_FILE = re.compile(r"chunk-(\d+)/file-(\d+)\.parquet$")
_META_CHUNK, _META_FILE = "meta/episodes/chunk_index", "meta/episodes/file_index"


class RepairError(ValueError):
    """The dataset cannot be repaired as it is (no wrench, no force mask, damaged files)."""


@dataclass
class Repairs:
    stats: list[str] = field(default_factory=list)  # how the wrench statistics differed
    episode_rows: int = 0  # episodes-table rows whose own file index was wrong

    def __str__(self) -> str:
        parts = []
        if self.stats:
            parts.append("wrench statistics were not its force frames' (" + "; ".join(self.stats) + ")")
        if self.episode_rows:
            parts.append(f"{self.episode_rows} episode rows named the wrong metadata file")
        return "; ".join(parts) or "nothing was wrong"


def force_frames(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's wrench (N, 6) and ``has_force`` (N,), read from the data files' two columns."""
    wrench, mask = [], []
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=[OBS_WRENCH, HAS_FORCE])
        wrench.append(np.asarray(table.column(OBS_WRENCH).to_pylist(), np.float64).reshape(-1, WRENCH_DIM))
        mask.append(np.asarray(table.column(HAS_FORCE).to_pylist(), np.float64).reshape(-1))
    if not wrench:
        raise RepairError(f"{root}: no data files under data/")
    return np.concatenate(wrench), np.concatenate(mask)


def repair_episode_files(root: Path) -> int:
    """Point every episodes-table row at the file that holds it; returns the rows changed."""
    changed = 0
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        match = _EPISODES_FILE.search(path.as_posix())
        if match is None:
            continue
        chunk, file = int(match.group(1)), int(match.group(2))
        table = pq.read_table(path)
        if _META_CHUNK not in table.column_names or _META_FILE not in table.column_names:
            continue
        wrong = sum(
            (c, f) != (chunk, file)
            for c, f in zip(
                table.column(_META_CHUNK).to_pylist(), table.column(_META_FILE).to_pylist(), strict=True
            )
        )
        if not wrong:
            continue
        for name, value in ((_META_CHUNK, chunk), (_META_FILE, file)):
            i = table.column_names.index(name)
            table = table.set_column(i, name, pa.array([value] * len(table), table.schema.field(i).type))
        fsutil.write_parquet(root, path, table, durable=True)
        changed += wrong
    return changed


def repair(root: str | Path) -> Repairs:
    """Repair ``root`` in place (see the module docstring); returns what was wrong."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = Path(root)
    check_local(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    missing = [k for k in (OBS_WRENCH, HAS_FORCE) if k not in info.get("features", {})]
    if missing:
        raise RepairError(
            f"{root} lacks {missing}: not a LIFT dataset (convert it with lift-convert-vision, or restore the "
            "removed feature)"
        )
    done = Repairs(episode_rows=repair_episode_files(root))
    meta = LeRobotDatasetMetadata(root.name, root=root)
    done.stats = wrench_stats_differences(meta.stats, root, OBS_WRENCH)
    wrench, has_force = force_frames(root)
    stats = dict(meta.stats or {})
    stats[OBS_WRENCH] = masked_wrench_stats(wrench, has_force)
    fsutil.write_json(root, root / STATS_PATH, serialize_dict(stats), durable=True)
    return done


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, help="the dataset's local directory")
    args = parser.parse_args(argv)
    pin_threads()
    try:
        done = repair(args.root)
    except RepairError as err:
        raise SystemExit(f"repair: {err}") from None
    print(f"repair: {args.root}: {done}; its wrench statistics are now its force frames'")


if __name__ == "__main__":
    main()
