"""Any LeRobotDataset (local or from the hub) -> a vision-only LIFT dataset (``lift-convert-vision``).

The new dataset is written elsewhere (never in place) by LeRobot's own ``add_features``: every original
column, frame, image and video is copied as is (videos byte for byte), and three columns are added:
``observation.wrench`` = the zero placeholder, ``has_force`` = 0, ``intervention`` = 0. Their
per-episode and dataset statistics are added too, so LeRobot's tools and normalisers find them.

The conversion is atomic: it is written to a temporary directory beside the target and renamed into
place at the end, so a conversion killed mid-way leaves no half-converted dataset at the target (one
that would validate but lack the wrench stats). A killed run's temporary directory is removed by the next.

The command is :mod:`lerobot_lift.scripts.lift_convert_vision`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import get_feature_stats
from lerobot.datasets.dataset_tools import add_features
from lerobot.datasets.io_utils import write_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import EPISODES_DIR
from lerobot.utils.utils import flatten_dict

from lerobot_lift.data import fsutil
from lerobot_lift.data.integrity import check_local
from lerobot_lift.data.schema import check_repo_id, feature_problems, force_features
from lerobot_lift.data.stats import identity_stats
from lerobot_lift.data.validation import LIFTDatasetError
from lerobot_lift.keys import (
    DEFAULT_WRENCH_FRAME,
    FORCE_KEYS,
    HAS_FORCE,
    INTERVENTION,
    OBS_WRENCH,
    WRENCH_DIM,
)

logger = logging.getLogger(__name__)


def _zero_stats(shape: tuple[int, ...], count: int) -> dict[str, np.ndarray]:
    # LeRobot's own stats of an all-zero column (shape (1,) columns are stored as (N,) scalars).
    data = np.zeros((count, *shape), dtype=np.float32)
    return get_feature_stats(data.reshape(count) if shape == (1,) else data, axis=0, keepdims=shape == (1,))


def _add_episode_stats(root: Path, features: dict[str, dict]) -> None:
    """Append the new features' per-episode stats columns to every episodes-metadata file."""
    for path in sorted((root / EPISODES_DIR).glob("*/*.parquet")):
        table = pq.read_table(path)
        lengths = table.column("length").to_pylist()
        new_cols: dict[str, list] = {}
        for length in lengths:
            for key in FORCE_KEYS:
                stats = _zero_stats(tuple(features[key]["shape"]), int(length))
                for name, value in flatten_dict({"stats": {key: stats}}).items():
                    new_cols.setdefault(name, []).append(value.tolist())
        for name, values in new_cols.items():
            table = table.append_column(name, pa.array(values))
        fsutil.write_parquet(root, path, table)


def _temporary_dir(output_dir: Path) -> Path:
    # Beside the target (same filesystem, so the final rename is atomic), named after the writer's pid.
    return output_dir.parent / f".{output_dir.name}.lift-convert-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def _remove_abandoned_temporaries(output_dir: Path) -> None:
    """Temporary directories of conversions to ``output_dir`` whose process is gone (killed mid-way)."""
    for path in output_dir.parent.glob(f".{output_dir.name}.lift-convert-*"):
        try:
            pid = int(path.name.rsplit("-", 2)[-2])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
            continue  # a conversion still running
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        logger.info(f"Removing {path}, left by an interrupted conversion (pid {pid})")
        shutil.rmtree(path, ignore_errors=True)


def convert_vision_dataset(
    source: LeRobotDataset | str,
    output_dir: str | Path,
    repo_id: str | None = None,
    *,
    root: str | Path | None = None,
    revision: str | None = None,
    wrench_frame: str = DEFAULT_WRENCH_FRAME,
    sensor_rate_hz: float | None = None,
) -> LeRobotDataset:
    """Write ``source`` (a dataset or a repo id) as a vision-only LIFT dataset at ``output_dir``.

    Args:
        source: a loaded ``LeRobotDataset`` or a repo id (read from ``root``, else from the hub).
        output_dir: where the new dataset goes; must not exist and must not be the source.
        repo_id: the new dataset's repo id (default: ``<source repo id>_lift``).
        wrench_frame / sensor_rate_hz: recorded in the wrench feature's ``info``, so that the schema
            matches the force dataset this one will be mixed with.
    """
    if isinstance(source, str):
        check_local(root)  # a damaged or incomplete local source is named, not looked for on the hub
        source = LeRobotDataset(source, root=root, revision=revision)
    output_dir = Path(output_dir)
    out, src = output_dir.resolve(), Path(source.root).resolve()
    if out == src or src in out.parents or out in src.parents:
        raise ValueError(
            f"output_dir {output_dir} is the source dataset {source.root}, inside it or around it; conversion "
            "never writes in place: give it a directory of its own"
        )
    if repo_id is not None:
        check_repo_id(repo_id, "output_repo_id")
    if output_dir.exists():
        raise FileExistsError(f"{output_dir} already exists; conversion always writes a new dataset")

    present = [k for k in FORCE_KEYS if k in source.meta.features]
    if present:
        raise LIFTDatasetError(
            f"{source.repo_id} already has {present}; it is not a vision-only dataset to convert"
        )
    new_features = force_features(wrench_frame, sensor_rate_hz)
    problems = feature_problems({**source.meta.features, **new_features})
    if problems:
        raise LIFTDatasetError(f"Cannot convert {source.repo_id}: " + "; ".join(problems))

    n = source.meta.total_frames
    values = {
        OBS_WRENCH: np.zeros((n, WRENCH_DIM), dtype=np.float32),
        HAS_FORCE: np.zeros(n, dtype=np.float32),
        INTERVENTION: np.zeros(n, dtype=np.float32),
    }
    repo_id = repo_id or f"{source.repo_id}_lift"
    logger.info(f"Converting {source.repo_id} ({n} frames) to {repo_id} at {output_dir}")
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    _remove_abandoned_temporaries(output_dir)
    tmp = _temporary_dir(output_dir)
    try:
        add_features(
            source,
            {key: (values[key], new_features[key]) for key in FORCE_KEYS},
            output_dir=tmp,
            repo_id=repo_id,
        )
        _add_episode_stats(tmp, new_features)
        stats = dict(source.meta.stats or {})
        # No force anywhere: identity wrench stats, so the placeholder normalises to exactly zero.
        stats[OBS_WRENCH] = identity_stats(WRENCH_DIM, count=max(n, 1))
        stats[HAS_FORCE] = _zero_stats((1,), n)
        stats[INTERVENTION] = _zero_stats((1,), n)
        write_stats(stats, tmp)
        fsutil.fsync_dir(tmp)
        # The commit point. rename() refuses a target created meanwhile rather than merging into it.
        os.rename(tmp, output_dir)
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(tmp)
        raise
    fsutil.fsync_dir(output_dir.parent)
    return LeRobotDataset(repo_id, root=output_dir)
