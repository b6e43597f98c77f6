"""Issue 35, item 1: ``lift-train`` and ``lerobot-train --policy.type=lift`` under LeRobot's distributed runtime
(torchrun, 2 CPU processes, gloo).

The references are computed independently: the one global batch sequence by the project's sampler in this
process, and the training itself by one process with gradient accumulation over the same global batch (2 micro-
batches of 8 per update, where 2 ranks take one each)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file

from lerobot_lift.data.growing import GrowingLeRobotDataset
from lerobot_lift.data.mixing import LIFTMixedDataset
from lerobot_lift.data.samplers import SymmetricMixSampler
from lerobot_lift.data.synthetic import make_force_dataset, make_vision_dataset
from lerobot_lift.online.training import rank_trace_path

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
CAMS = {"wrist": (32, 32, 3)}
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
# A deterministic ACT (no dropout, no VAE, frozen batch norm): two runs on the same batches give the same numbers.
ACT = [
    "--policy.type=act",
    "--policy.dim_model=16",
    "--policy.n_heads=2",
    "--policy.dim_feedforward=32",
    "--policy.n_encoder_layers=1",
    "--policy.n_decoder_layers=1",
    "--policy.chunk_size=2",
    "--policy.n_action_steps=2",
    "--policy.pretrained_backbone_weights=null",
    "--policy.use_vae=false",
    "--policy.dropout=0.0",
    "--policy.optimizer_lr=1e-3",  # large enough that four updates move the weights measurably
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
]
SEED = 1000  # lerobot-train's default


def launch(args: list[str], ranks: int, cwd: Path, script: list[str] | None = None) -> str:
    """``lift-train`` (or ``script``) on ``ranks`` processes; its output."""
    target = script or ["-m", "lerobot_lift.scripts.lift_train"]
    launcher = (
        [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={ranks}"]
        if ranks > 1
        else [sys.executable]
    )
    proc = subprocess.run(
        [*launcher, *target, *args], env=ENV, cwd=cwd, capture_output=True, text=True, timeout=1800
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return proc.stdout + proc.stderr


def trace(path: Path, rank: int = 0) -> list[dict]:
    return [json.loads(line) for line in rank_trace_path(path, rank).read_text().splitlines()]


def weights(run: Path, step: int) -> dict:
    return load_file(run / f"checkpoints/{step:06d}/pretrained_model/model.safetensors")


def max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


@pytest.fixture(scope="module")
def act_runs(tmp_path_factory):
    """A: 2 ranks x batch 8, 4 steps, checkpoints at 2 and 4. B: 1 process, 2 micro-batches of 8 per update,
    8 steps (4 updates), checkpoints at 4 and 8. C: A's step-2 checkpoint resumed on 1 process (accumulating 2)
    to the end of B's sequence. D: B's step-4 checkpoint resumed on 2 ranks to the same end."""
    tmp = tmp_path_factory.mktemp("ddp")
    make_vision_dataset(tmp / "dv", (12, 10), cameras=CAMS)
    make_force_dataset(tmp / "df", (6, 5), cameras=CAMS)
    data = [
        "--dataset.repo_id=synthetic/d_v",
        f"--dataset.root={tmp / 'dv'}",
        "--dataset.video_backend=pyav",
        "--online.repo_id=synthetic/d_f",
        f"--online.root={tmp / 'df'}",
        "--batch_size=8",
        "--num_workers=0",
        "--log_freq=1",
        "--trackio.enable=false",
    ]
    accumulate = ["--accelerator.gradient_accumulation.steps=2"]
    a_log = launch(
        [
            *data,
            *ACT,
            "--steps=4",
            "--save_freq=2",
            f"--output_dir={tmp / 'A'}",
            f"--sampler.trace_path={tmp / 'A.jsonl'}",
        ],
        2,
        tmp,
    )
    launch(
        [
            *data,
            *ACT,
            *accumulate,
            "--steps=8",
            "--save_freq=4",
            f"--output_dir={tmp / 'B'}",
            f"--sampler.trace_path={tmp / 'B.jsonl'}",
        ],
        1,
        tmp,
    )

    def resume(src: Path, step: int, dst: Path, ranks: int, *extra: str) -> str:
        shutil.copytree(src / "checkpoints" / f"{step:06d}", dst / "checkpoints" / f"{step:06d}")
        config = dst / "checkpoints" / f"{step:06d}/pretrained_model/train_config.json"
        saved = json.loads(config.read_text())
        config.write_text(json.dumps({**saved, "output_dir": str(dst)}))
        return launch(
            [f"--config_path={config}", "--resume=true", *extra, f"--sampler.trace_path={dst}.jsonl"],
            ranks,
            tmp,
        )

    c_log = resume(tmp / "A", 2, tmp / "C", 1, "--steps=6", *accumulate)
    resume(tmp / "B", 4, tmp / "D", 2, "--steps=6", "--accelerator.gradient_accumulation.steps=1")
    return {"tmp": tmp, "A_log": a_log, "C_log": c_log}


def global_sequence(tmp: Path, n: int) -> list[list[tuple[int, int]]]:
    """The first ``n`` batches of the one sequence, as (source, index within its dataset)."""
    mixed = LIFTMixedDataset(
        LeRobotDataset("synthetic/d_v", root=tmp / "dv", video_backend="pyav"),
        GrowingLeRobotDataset("synthetic/d_f", tmp / "df", video_backend="pyav"),
    )
    it = iter(SymmetricMixSampler(mixed, 8, seed=SEED))
    off = mixed.online_offset
    return [[(int(g >= off), g - off * (g >= off)) for g in (next(it) for _ in range(8))] for _ in range(n)]


def pairs(entry: dict) -> list[tuple[int, int]]:
    return list(zip(entry["source"], entry["index"], strict=True))


def test_two_ranks_take_alternate_batches_of_one_sequence_each_half_online(act_runs):
    tmp = act_runs["tmp"]
    assert "Effective batch size: 8 x 2 dp workers x 1 grad accum = 16" in act_runs["A_log"]
    ranks = [trace(tmp / "A.jsonl", r) for r in (0, 1)]
    expected = global_sequence(tmp, 8)
    for r, entries in enumerate(ranks):
        assert [e["step"] for e in entries] == [1, 2, 3, 4]
        assert [e["batch"] for e in entries] == [2 * t + r for t in range(4)]  # rank r: batches r, r+2, ...
        for e in entries:
            assert pairs(e) == expected[e["batch"]]
            assert sum(e["source"]) == 4  # 1:1 on every rank, so 8 of every 16 globally
    for a, b in zip(*ranks, strict=True):
        # within one step the ranks draw different D_v frames (D_f is a replay buffer, drawn with replacement)
        offline = [i for s, i in pairs(a) + pairs(b) if s == 0]
        assert len(offline) == len(set(offline)) == 8


def test_two_ranks_train_as_one_process_does_at_the_same_global_batch(act_runs):
    tmp = act_runs["tmp"]
    ranks = [trace(tmp / "A.jsonl", r) for r in (0, 1)]
    single = trace(tmp / "B.jsonl")
    assert [e["batch"] for e in single] == list(range(8))
    for t in range(4):
        two = (ranks[0][t]["loss"] + ranks[1][t]["loss"]) / 2
        one = (single[2 * t]["loss"] + single[2 * t + 1]["loss"]) / 2
        assert two == pytest.approx(one, rel=1e-6, abs=1e-7), t
    # the weights after 4 updates: the same to float32 rounding (measured: identical), having moved
    assert max_diff(weights(tmp / "A", 4), weights(tmp / "B", 8)) <= 1e-6
    assert max_diff(weights(tmp / "A", 2), weights(tmp / "A", 4)) > 1e-3


def test_a_checkpoint_resumes_on_another_number_of_processes(act_runs):
    tmp = act_runs["tmp"]
    single = trace(tmp / "B.jsonl")
    # 2 ranks -> 1 process: the sequence goes on at batch 4, and training ends where B's did
    assert "Resuming a checkpoint of 2 DDP processes on 1" in act_runs["C_log"]
    resumed = trace(tmp / "C.jsonl")
    assert [e["batch"] for e in resumed] == [4, 5, 6, 7]
    for e in resumed:
        assert pairs(e) == pairs(single[e["batch"]]) and e["loss"] == pytest.approx(
            single[e["batch"]]["loss"], rel=1e-6
        )
    assert max_diff(weights(tmp / "C", 6), weights(tmp / "B", 8)) <= 1e-6
    # 1 process -> 2 ranks
    back = [trace(tmp / "D.jsonl", r) for r in (0, 1)]
    assert [e["batch"] for e in back[0]] == [4, 6] and [e["batch"] for e in back[1]] == [5, 7]
    for e in back[0] + back[1]:
        assert pairs(e) == pairs(single[e["batch"]])
    assert max_diff(weights(tmp / "D", 6), weights(tmp / "B", 8)) <= 1e-6


def test_lift_on_two_ranks_adaptive_mix_and_a_growing_df_agree_on_every_rank(tmp_path):
    """The LIFT policy's per-source losses reduced over ranks drive one w_on; an episode committed mid-run (by
    rank 0, after step 2) is seen by both ranks at the same step and never sampled before."""
    cams = {"wrist": (16, 16, 3)}
    make_vision_dataset(tmp_path / "dv", (12, 12), cameras=cams, state_dim=8, action_dim=7)
    make_force_dataset(tmp_path / "df", (12, 11), cameras=cams, state_dim=8, action_dim=7)
    args = [
        "--policy.type=lift",
        f"--config_path={ROOT / 'configs/policy/lift_tiny.json'}",
        "--dataset.repo_id=synthetic/d_v",
        f"--dataset.root={tmp_path / 'dv'}",
        "--dataset.video_backend=pyav",
        "--online.repo_id=synthetic/d_f",
        f"--online.root={tmp_path / 'df'}",
        "--sampler.kind=adaptive",
        "--sampler.window=2",
        "--steps=6",
        "--batch_size=4",
        "--num_workers=0",
        "--log_freq=1",
        "--trackio.enable=false",
        f"--output_dir={tmp_path / 'out'}",
        f"--sampler.trace_path={tmp_path / 'trace.jsonl'}",
    ]
    log = launch(args, 2, tmp_path, script=[str(ROOT / "tests/lift_dist_trainer.py"), "2"])
    assert "APPENDED episode 2 after step 2" in log
    ranks = [trace(tmp_path / "trace.jsonl", r) for r in (0, 1)]
    assert [e["step"] for e in ranks[0]] == [e["step"] for e in ranks[1]] == list(range(1, 7))
    for a, b in zip(*ranks, strict=True):
        # one w_on and one D_f view on every rank, from per-source losses reduced over ranks
        assert a["w_on"] == b["w_on"] and a["online_episodes"] == b["online_episodes"]
        for key in ("loss_offline", "loss_online"):
            assert a.get(key) == b.get(key)
            own = [
                (
                    e["rank_losses"][key],
                    len(e["source"]) - sum(e["source"]) if key == "loss_offline" else sum(e["source"]),
                )
                for e in (a, b)
                if key in e["rank_losses"]
            ]
            if own:
                want = sum(v * n for v, n in own) / sum(n for _, n in own)
                assert a[key] == pytest.approx(want, rel=1e-6)
    assert ranks[0][-1]["w_on"] != 0.5  # the losses moved it
    # the episode appended after step 2: on both ranks from one step, never sampled before it
    views = [e["online_episodes"] for e in ranks[0]]
    assert views[0] == 2 and views[-1] == 3
    first = views.index(3)
    new = 23  # D_f's frames before the new episode (12 + 11)
    for e in ranks[0] + ranks[1]:
        online = [i for s, i in pairs(e) if s == 1]
        assert all(i < e["online_frames"] for i in online)
        if e["online_episodes"] == 2:
            assert all(i < new for i in online)
    assert ranks[0][first]["online_frames"] == new + 20


def test_lerobot_train_runs_lift_on_two_ranks(tmp_path):
    """Plain ``lerobot-train --policy.type=lift`` (no mix) on a force dataset, under torchrun."""
    from lerobot_lift import LIFTPolicy

    make_force_dataset(tmp_path / "df", (8, 8), cameras={"wrist": (16, 16, 3)}, state_dim=8, action_dim=7)
    out = tmp_path / "out"
    args = [
        "--policy.type=lift",
        f"--config_path={ROOT / 'configs/policy/lift_tiny.json'}",
        "--dataset.repo_id=synthetic/d_f",
        f"--dataset.root={tmp_path / 'df'}",
        "--dataset.video_backend=pyav",
        "--steps=2",
        "--batch_size=4",
        "--num_workers=0",
        "--trackio.enable=false",
        f"--output_dir={out}",
    ]
    log = launch(
        args,
        2,
        tmp_path,
        script=["-m", "lerobot.scripts.lerobot_train", "--discover_packages_path=lerobot_lift"],
    )
    assert "Effective batch size: 4 x 2 dp workers x 1 grad accum = 8" in log
    policy = LIFTPolicy.from_pretrained(out / "checkpoints/000002/pretrained_model")
    assert policy.config.type == "lift" and policy.config.uses_force
    assert all(np.isfinite(v.float().numpy()).all() for v in policy.state_dict().values())
