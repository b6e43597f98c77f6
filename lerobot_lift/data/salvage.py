"""Keep every episode of a damaged dataset whose files are whole: ``python -m lerobot_lift.data.salvage``.

    python -m lerobot_lift.data.salvage --root=outputs/run/online --out=outputs/run/online.salvaged

The episodes held by a file that cannot be read (:func:`lerobot_lift.data.integrity.damaged_files`) are
lost; every other episode is read and written again, frame for frame with its episode info, into a new
dataset at ``--out`` with the same features, by ``ForceEpisodeRecorder``. The damaged dataset is left as it
is: move it aside and the salvaged one into its place yourself (``mv online online.damaged && mv
online.salvaged online``). Metadata that cannot be read (``info.json``, the episodes tables) leaves nothing to
go by: restore it from a copy.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from lerobot_lift.data.integrity import damaged_files
from lerobot_lift.data.recorder import ForceEpisodeRecorder, episode_info
from lerobot_lift.data.validation import LIFTDatasetError
from lerobot_lift.threads import pin_threads

# Columns LeRobot adds to every frame; the recorder writes them itself.
_DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def salvage(root: str | Path, out: str | Path, repo_id: str | None = None) -> tuple[list[int], list[int]]:
    """Copy the readable episodes of ``root`` into a new dataset at ``out``: (kept, lost) episode indices.

    Each kept episode is read from its own files only (pyarrow for its data rows, PyAV for its video
    frames): LeRobot's loader would read the damaged files too."""
    import pyarrow.parquet as pq
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.video_utils import decode_video_frames

    root, out = Path(root), Path(out)
    damaged = damaged_files(root)
    unknown = [d for d in damaged if d.episodes is None]
    if unknown:
        raise LIFTDatasetError(
            f"Cannot salvage {root}: its metadata cannot be read ({', '.join(str(d.path) for d in unknown)}); "
            "restore it from a copy"
        )
    repo_id = repo_id or root.name
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    lost = sorted({e for d in damaged for e in d.episodes})
    kept = [e for e in range(meta.total_episodes) if e not in lost]
    features = {k: v for k, v in meta.features.items() if k not in _DEFAULT_COLUMNS}
    videos = [k for k, ft in features.items() if ft["dtype"] == "video"]
    hf_features = get_hf_features_from_features(meta.features)
    tasks = (
        {int(row.task_index): task for task, row in meta.tasks.iterrows()} if meta.tasks is not None else {}
    )
    recorder = ForceEpisodeRecorder.create(
        repo_id, out, meta.fps, features, robot_type=meta.robot_type, use_videos=bool(videos)
    )
    try:
        for ep in kept:
            row = meta.episodes[ep]
            data = root / meta.data_path.format(
                chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
            )
            frames = sorted(
                pq.read_table(data, filters=[("episode_index", "==", ep)]).to_pylist(),
                key=lambda r: r["frame_index"],
            )
            decoded = {}
            for key in videos:
                path = root / meta.get_video_file_path(ep, key)
                stamps = [row[f"videos/{key}/from_timestamp"] + f["timestamp"] for f in frames]
                decoded[key] = decode_video_frames(path, stamps, 1e-4, backend="pyav", return_uint8=True)
            for i, values in enumerate(frames):
                example = hf_features.decode_example({k: v for k, v in values.items() if k in hf_features})
                frame = {"task": tasks[int(values["task_index"])]}
                for key, ft in features.items():
                    if key in decoded:
                        frame[key] = np.ascontiguousarray(decoded[key][i].permute(1, 2, 0).numpy())
                    elif ft["dtype"] == "image":
                        frame[key] = np.asarray(example[key])
                    else:
                        frame[key] = np.asarray(example[key], dtype=ft["dtype"]).reshape(ft["shape"])
                recorder.add_frame(frame)
            recorder.save_episode(episode_info(meta, ep))
    finally:
        recorder.finalize()
    return kept, lost


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", required=True, help="the damaged dataset")
    parser.add_argument("--out", required=True, help="where the salvaged dataset is written (must not exist)")
    parser.add_argument("--repo_id", default=None)
    args = parser.parse_args(argv)
    pin_threads()
    try:
        kept, lost = salvage(args.root, args.out, args.repo_id)
    except (LIFTDatasetError, FileExistsError) as e:
        print(f"salvage: {e}", file=sys.stderr)
        sys.exit(2)
    print(
        f"salvage: kept {len(kept)} episodes in {args.out}; lost {len(lost)} ({lost}) with their damaged files"
    )


if __name__ == "__main__":
    main()
