"""Data-path throughput, measured side by side in one run.

1. Loader: samples per CPU-second (per second with workers) of the mixed dataset + symmetric sampler
   against plain ``LeRobotDataset`` loaders over the same frames: D_v alone, D_f alone, and their 1:1
   mixture's expected rate ``1 / (0.5/r_v + 0.5/r_f)``. The mix is measured twice: with D_f loaded at
   once, and with D_f grown episode by episode through ``refresh()`` (as during online DAgger), and
   on exactly the plain loaders' frames (ratio 0: D_v only, ratio 1: D_f only). Goal: mixed >= 0.9x.
2. Recorder: frames per wall-second of ``ForceEpisodeRecorder`` (``add_frame`` + ``save_episode``,
   camera frames included). Goal: >= 10x the 10 Hz control rate.

Usage::

    python benchmarks/data_throughput.py                 # png and mp4 cameras, 96x96
    python benchmarks/data_throughput.py --size 224 --storage video
"""

import argparse
import itertools
import shutil
import tempfile
import time
from pathlib import Path

import av
import numpy as np
import torch
from lerobot.configs import RGBEncoderConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.sampler import EpisodeAwareSampler

from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.data.recorder import ForceEpisodeRecorder
from lerobot_lift.data.samplers import SymmetricMixSampler
from lerobot_lift.data.schema import lift_schema
from lerobot_lift.data.synthetic import frame_values, make_vision_dataset, record_force_episode
from lerobot_lift.threads import Threads, apply_threads

FPS = 10


class Timed:
    """A warmed-up loader iterator, timed a few batches at a time.

    The machine this runs on is shared: rates drift with other jobs' load. The loaders are therefore
    timed in short interleaved rounds and compared by their best round (interference only ever slows
    a round down, as with ``timeit``), and without workers the clock is this process's CPU time.
    """

    def __init__(self, dataset, sampler, batch_size: int, num_workers: int):
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers
        )
        self.batch_size = batch_size
        self.clock = time.process_time if num_workers == 0 else time.perf_counter
        self.it = iter(loader)
        next(self.it)  # warm-up: decoder caches, worker start
        self.rates: list[float] = []

    def run(self, batches: int) -> None:
        start = self.clock()
        for _ in range(batches):
            next(self.it)
        self.rates.append(batches * self.batch_size / (self.clock() - start))


def plain_sampler(ds: LeRobotDataset, seed: int = 0):
    # What lerobot-train uses for a single dataset; cycled so it never runs out.
    s = EpisodeAwareSampler(
        ds.meta.episodes["dataset_from_index"], ds.meta.episodes["dataset_to_index"], shuffle=True, seed=seed
    )
    return itertools.chain.from_iterable(s for _ in itertools.count())


class _Endless(torch.utils.data.Sampler):
    def __init__(self, make):
        self._make = make

    def __iter__(self):
        return iter(self._make())


def bench_loader(root: Path, size: int, storage: str, episodes: int, length: int, args) -> dict[str, float]:
    cams = {"wrist": (size, size, 3)}
    use_videos = storage == "video"
    # Same codec as make_vision_dataset's D_v, so both sides decode the same kind of stream.
    encoder = RGBEncoderConfig(vcodec="h264") if use_videos else None
    dv = make_vision_dataset(root / "dv", [length] * episodes, cameras=cams, use_videos=use_videos)
    # D_f written once as a whole, and once episode by episode while a reader refreshes after each.
    features = lift_schema(cams, 4, 3, use_videos=use_videos)
    with ForceEpisodeRecorder.create("bench/d_f", root / "df", FPS, features, video_encoder=encoder) as rec:
        for ep in range(episodes):
            record_force_episode(rec, ep, length, cameras=cams)
    rec = ForceEpisodeRecorder.create(
        "bench/d_f_grown", root / "df_grown", FPS, features, video_encoder=encoder
    )
    record_force_episode(rec, 0, length, cameras=cams)
    grown = GrowingLeRobotDataset("bench/d_f_grown", root / "df_grown", video_backend="pyav")
    for ep in range(1, episodes):
        record_force_episode(rec, ep, length, cameras=cams)
        grown.refresh()
    rec.finalize()

    dv = LeRobotDataset("synthetic/d_v", root=root / "dv", video_backend="pyav")
    df = LeRobotDataset("bench/d_f", root=root / "df", video_backend="pyav")
    mixed = LIFTMixedDataset(dv, GrowingLeRobotDataset("bench/d_f", root / "df", video_backend="pyav"))
    mixed_grown = LIFTMixedDataset(dv, grown)

    b, w = args.batch_size, args.num_workers
    timed = {
        "plain_dv": Timed(dv, _Endless(lambda: plain_sampler(dv)), b, w),
        # The same plain loader again: the measurement's noise floor (its ratio "should" be 1.00).
        "plain_dv_again": Timed(dv, _Endless(lambda: plain_sampler(dv, seed=1)), b, w),
        "plain_df": Timed(df, _Endless(lambda: plain_sampler(df)), b, w),
        "mixed": Timed(mixed, SymmetricMixSampler(mixed, b), b, w),
        "mixed_grown": Timed(mixed_grown, SymmetricMixSampler(mixed_grown, b), b, w),
        # Exactly the plain loaders' frames, through the mix: all offline, all online.
        "mixed_dv_only": Timed(mixed, SymmetricMixSampler(mixed, b, online_ratio=0.0), b, w),
        "mixed_df_only": Timed(mixed, SymmetricMixSampler(mixed, b, online_ratio=1.0), b, w),
    }
    for _ in range(args.repeats):
        for t in timed.values():
            t.run(args.batches)
    rates = {k: max(t.rates) for k, t in timed.items()}
    rates["plain_1to1"] = 1.0 / (0.5 / rates["plain_dv"] + 0.5 / rates["plain_df"])
    return rates


def smooth_image(i: int, size: int) -> np.ndarray:
    """A moving gradient with mild sensor noise: compresses roughly like a camera image."""
    y, x = np.mgrid[0:size, 0:size]
    noise = np.random.default_rng(i).normal(0, 4, (size, size, 3))
    base = np.stack([x * 255 / size + 3 * i, y * 255 / size, np.full_like(x, 128.0)], -1)
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def bench_recorder(root: Path, size: int, storage: str, episodes: int, length: int, smooth: bool) -> dict:
    cams = {"wrist": (size, size, 3)}
    features = lift_schema(cams, 7, 7, use_videos=storage == "video")
    encoder = RGBEncoderConfig(vcodec="h264") if storage == "video" and size < 32 else None
    frames = [frame_values(0, 0, i, cams, 7, 7) for i in range(length)]  # generated outside the timing
    if smooth:
        for i, v in enumerate(frames):
            v["observation.images.wrist"] = smooth_image(i, size)
    add_s = save_s = 0.0
    # Wall time: the recorder writes images from threads and encodes video, and the control loop
    # waits for it in real time.
    name = f"rec_{'smooth' if smooth else 'noise'}"
    with ForceEpisodeRecorder.create("bench/rec", root / name, FPS, features, video_encoder=encoder) as rec:
        for _ in range(episodes):
            t0 = time.perf_counter()
            for v in frames:
                rec.add_frame({**v, "task": "bench"})
            t1 = time.perf_counter()
            rec.save_episode()
            add_s += t1 - t0
            save_s += time.perf_counter() - t1
    total = episodes * length
    return {
        "frames_per_s": total / (add_s + save_s),
        "add_frame_ms": 1000 * add_s / total,
        "save_episode_s": save_s / episodes,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=96, help="square camera size in pixels")
    p.add_argument("--storage", choices=["image", "video", "both"], default="both")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--length", type=int, default=100, help="frames per episode")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=2, help="batches per timed round")
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--repeats", type=int, default=30, help="interleaved timed rounds per loader")
    p.add_argument("--rec-episodes", type=int, default=3)
    p.add_argument("--rec-length", type=int, default=200, help="frames per recorded episode (20 s at 10 Hz)")
    args = p.parse_args()

    storages = ["image", "video"] if args.storage == "both" else [args.storage]
    apply_threads(Threads(1, "data_throughput times its loaders at one thread"))
    av.logging.set_level(av.logging.ERROR)  # encoder statistics would bury the results
    for storage in storages:
        root = Path(tempfile.mkdtemp(prefix="lift_bench_"))
        try:
            r = bench_loader(root, args.size, storage, args.episodes, args.length, args)
            recs = {
                kind: bench_recorder(
                    root, args.size, storage, args.rec_episodes, args.rec_length, kind == "smooth"
                )
                for kind in ("noise", "smooth")
            }
        finally:
            shutil.rmtree(root, ignore_errors=True)
        cam = f"1 camera {args.size}x{args.size} {'mp4' if storage == 'video' else 'png'}"
        unit = "CPU-s" if args.num_workers == 0 else "s"
        print(
            f"\n== {cam}, batch {args.batch_size}, {args.num_workers} workers, best of {args.repeats} rounds of {args.batches} batches =="
        )
        print(f"plain LeRobotDataset D_v          {r['plain_dv']:8.1f} samples/{unit}")
        print(
            f"plain LeRobotDataset D_v, again   {r['plain_dv_again']:8.1f} samples/{unit}  "
            f"ratio {r['plain_dv_again'] / r['plain_dv']:.2f}x (noise floor)"
        )
        print(f"plain LeRobotDataset D_f          {r['plain_df']:8.1f} samples/{unit}")
        print(f"plain 1:1 mixture (expected)      {r['plain_1to1']:8.1f} samples/{unit}")
        print(
            f"mixed, D_f loaded at once         {r['mixed']:8.1f} samples/{unit}  ratio {r['mixed'] / r['plain_1to1']:.2f}x"
        )
        print(
            f"mixed, D_f grown by refresh()     {r['mixed_grown']:8.1f} samples/{unit}  "
            f"ratio {r['mixed_grown'] / r['plain_1to1']:.2f}x"
        )
        print(
            f"mixed, D_v frames only            {r['mixed_dv_only']:8.1f} samples/{unit}  "
            f"ratio {r['mixed_dv_only'] / r['plain_dv']:.2f}x (vs plain D_v)"
        )
        print(
            f"mixed, D_f frames only            {r['mixed_df_only']:8.1f} samples/{unit}  "
            f"ratio {r['mixed_df_only'] / r['plain_df']:.2f}x (vs plain D_f)"
        )
        for kind, rec in recs.items():
            label = "random-noise frames (worst case)" if kind == "noise" else "smooth frames"
            print(
                f"recorder, {label:<33}{rec['frames_per_s']:6.1f} frames/s  "
                f"ratio {rec['frames_per_s'] / FPS:.1f}x the {FPS} Hz control rate "
                f"(add_frame {rec['add_frame_ms']:.2f} ms, save_episode {rec['save_episode_s']:.2f} s "
                f"per {args.rec_length}-frame episode)"
            )


if __name__ == "__main__":
    main()
