"""Whether a dataset's committed files can still be read, before a recorder appends after them.

A recorder writes every file aside and renames it into place, so its own crash never leaves a damaged
committed file; a disk fault, a cut copy or a hand edit can. Appending after a damaged file would bury it
(LeRobot's later errors name no file), so :meth:`ForceEpisodeRecorder.open` refuses by file name
(:class:`DamagedDatasetError`), naming the episodes that file holds and the command that keeps the others
(``python -m lerobot_lift.data.salvage``). Checked: the metadata JSON, the tasks and episodes tables,
every data file's parquet footer and row count against the episodes it holds, and every video file's
container.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq
from lerobot.datasets.utils import DEFAULT_DATA_PATH, DEFAULT_VIDEO_PATH, INFO_PATH, STATS_PATH

from lerobot_lift.data.validation import LIFTDatasetError


class DamagedDatasetError(LIFTDatasetError):
    """A committed dataset file that cannot be read; the message names it, its episodes and the remedy."""


@dataclass(frozen=True)
class DamagedFile:
    path: Path
    error: str
    episodes: tuple[int, ...] | None  # None: not known (the episodes table itself is damaged)


def salvage_command(root: Path) -> str:
    return f"python -m lerobot_lift.data.salvage --root={root} --out={root}.salvaged"


def damaged_files(root: str | Path) -> list[DamagedFile]:
    """Every committed file of the dataset at ``root`` that cannot be read, with the episodes it holds."""
    root = Path(root)
    found: list[DamagedFile] = []
    if not (root / INFO_PATH).is_file():
        return [DamagedFile(root / INFO_PATH, "missing: no LeRobot dataset here", None)]
    for rel in (INFO_PATH, STATS_PATH):
        path = root / rel
        if path.exists():
            try:
                json.loads(path.read_text())
            except (OSError, ValueError) as e:
                found.append(DamagedFile(path, repr(e), None))
    if found:
        return found
    info = json.loads((root / INFO_PATH).read_text())
    tasks = root / "meta" / "tasks.parquet"
    if tasks.exists():
        try:
            pq.read_table(tasks)
        except Exception as e:
            found.append(DamagedFile(tasks, repr(e), None))
    episodes = []
    for path in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        try:
            episodes.extend(pq.read_table(path).to_pylist())
        except Exception as e:
            found.append(DamagedFile(path, repr(e), None))
    if found:
        return found
    committed = [row for row in episodes if row["episode_index"] < info["total_episodes"]]
    data_path = info.get("data_path", DEFAULT_DATA_PATH)
    video_path = info.get("video_path", DEFAULT_VIDEO_PATH)
    by_file: dict[Path, list[dict]] = {}
    for row in committed:
        data = root / data_path.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        by_file.setdefault(data, []).append(row)
    for path, rows in sorted(by_file.items()):
        held = tuple(int(r["episode_index"]) for r in rows)
        if not path.is_file():  # LeRobot would look for it on the hub ("Cannot reach huggingface.co")
            found.append(DamagedFile(path, "missing", held))
            continue
        try:
            metadata = pq.read_metadata(path)
        except Exception as e:
            found.append(DamagedFile(path, repr(e), held))
            continue
        frames = sum(int(r["dataset_to_index"]) - int(r["dataset_from_index"]) for r in rows)
        if metadata.num_rows < frames:
            found.append(DamagedFile(path, f"{metadata.num_rows} rows, its episodes count {frames}", held))
    for key, ft in info["features"].items():
        if ft.get("dtype") != "video":
            continue
        videos: dict[Path, list[int]] = {}
        for row in committed:
            chunk, file = row.get(f"videos/{key}/chunk_index"), row.get(f"videos/{key}/file_index")
            if chunk is None or file is None:
                continue
            path = root / video_path.format(video_key=key, chunk_index=chunk, file_index=file)
            videos.setdefault(path, []).append(int(row["episode_index"]))
        for path, held in sorted(videos.items()):
            problem = "missing" if not path.is_file() else _video_problem(path)
            if problem:
                found.append(DamagedFile(path, problem, tuple(held)))
    return found


def _video_problem(path: Path) -> str | None:
    """Why a committed video file cannot be read (it does not open, or holds fewer packets than its
    header counts frames: a cut file whose index survived), or None. Demuxed, not decoded: cheap."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                return "no video stream"
            stream = container.streams.video[0]
            expected = stream.frames
            packets = sum(1 for packet in container.demux(stream) if packet.size)
    except Exception as e:  # PyAV raises its own error types (a missing moov atom, a cut stream)
        return repr(e)
    if expected and packets < expected:
        return f"cut: {packets} of its {expected} frames are there"
    return None if packets else "no frames"


def check_readable(root: str | Path) -> None:
    """Raise :class:`DamagedDatasetError` naming every committed file of ``root`` that cannot be read."""
    root = Path(root)
    damaged = damaged_files(root)
    if not damaged:
        return
    lines = []
    for item in damaged:
        held = "episodes unknown" if item.episodes is None else f"episodes {list(item.episodes)}"
        lines.append(f"{item.path} ({held}): {item.error}")
    raise DamagedDatasetError(
        f"The dataset at {root} has committed files that cannot be read; nothing was appended:\n  - "
        + "\n  - ".join(lines)
        + f"\nKeep every episode whose files are whole with: {salvage_command(root)} (then move it into place), "
        "or restore the file from a copy."
    )


def check_local(root: str | Path | None) -> None:
    """:func:`check_readable` for a dataset given by a local root (a hub id without one is left to LeRobot)."""
    if root is not None and Path(root).is_dir():
        check_readable(root)
