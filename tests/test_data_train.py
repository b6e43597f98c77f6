"""Test group 7: lift-train (LeRobot's training loop + the LIFT hook) on a tiny D_v + D_f, end to end.

A tiny ACT (fast) stands in for the policy, plus one run with the tiny LIFT policy itself. Each run is a
subprocess, as ``lift-train`` is run in practice.
"""

import json
import math
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from lerobot_lift.data.synthetic import make_force_dataset, make_vision_dataset

pytestmark = pytest.mark.slow

CAMS = {"wrist": (32, 32, 3)}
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
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "TOKENIZERS_PARALLELISM": "false"}


def lift_train_args(tmp_path, *extra):
    return [
        "--dataset.repo_id=synthetic/d_v",
        f"--dataset.root={tmp_path / 'dv'}",
        "--dataset.video_backend=pyav",
        "--online.repo_id=synthetic/d_f",
        f"--online.root={tmp_path / 'df'}",
        f"--sampler.trace_path={tmp_path / 'trace.jsonl'}",
        "--batch_size=8",
        "--num_workers=0",
        "--log_freq=1",
        "--trackio.enable=false",
        *ACT,
        *extra,
    ]


def run_lift_train(args, timeout=1200):
    proc = subprocess.run(
        [sys.executable, "-m", "lerobot_lift.scripts.lift_train", *args],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout + proc.stderr


def read_trace(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def logged(log, name):
    return [float(v) for v in re.findall(rf" {name}:([0-9.]+)", log)]


@pytest.fixture
def datasets(tmp_path):
    make_vision_dataset(tmp_path / "dv", (12, 10), cameras=CAMS)
    make_force_dataset(tmp_path / "df", (8, 9), cameras=CAMS)
    return tmp_path


def test_symmetric_fractions_logged_and_resume_is_exact(datasets):
    tmp_path = datasets
    out = tmp_path / "out"
    log = run_lift_train(
        lift_train_args(
            tmp_path, "--sampler.online_ratio=0.25", "--steps=6", "--save_freq=3", f"--output_dir={out}"
        )
    )
    trace = read_trace(tmp_path / "trace.jsonl")
    assert [t["step"] for t in trace] == [1, 2, 3, 4, 5, 6]
    # Exactly 2 of every 8 samples online, and the log says so at every step.
    assert all(sum(t["source"]) == 2 for t in trace)
    assert logged(log, "frac_online") == [0.25] * 6
    assert logged(log, "w_on") == [0.25] * 6
    assert logged(log, "online_episodes") == [2.0] * 6
    assert (out / "checkpoints/000003/training_state/lift_sampler.json").is_file()

    (tmp_path / "trace.jsonl").rename(tmp_path / "trace_full.jsonl")
    run_lift_train(
        [f"--config_path={out / 'checkpoints/000003/pretrained_model/train_config.json'}", "--resume=true"]
    )
    resumed = read_trace(tmp_path / "trace.jsonl")
    full = read_trace(tmp_path / "trace_full.jsonl")
    assert [t["step"] for t in resumed] == [4, 5, 6]
    assert [(t["source"], t["index"]) for t in resumed] == [(t["source"], t["index"]) for t in full[3:]]


TRAINER = textwrap.dedent(
    """
    import itertools, json, sys
    from lerobot.policies.act.modeling_act import ACTPolicy

    # ACT with per-source losses in its output dict, as the LIFT policy reports them.
    original, calls, seen_path = ACTPolicy.forward, itertools.count(1), sys.argv[1]
    def forward(self, batch, *args, **kwargs):
        loss, out = original(self, batch, *args, **kwargs)
        c, source = next(calls), batch["source"]
        with open(seen_path, "a") as f:  # what reached the policy, through LeRobot's preprocessor
            f.write(json.dumps({k: list(batch[k].shape) for k in ("source", "has_force", "intervention")}) + "\\n")
        if (source == 0).any():
            out["loss_offline"] = 1.0 + 0.1 * c
        if (source == 1).any():
            out["loss_online"] = 0.5 + 0.2 * c
        return loss, out
    ACTPolicy.forward = forward

    from lerobot_lift.scripts.lift_train import main
    sys.argv = ["lift-train", *sys.argv[2:]]
    main()
    """
)
APPENDER = textwrap.dedent(
    f"""
    import sys
    from lerobot_lift.data.recorder import ForceEpisodeRecorder
    from lerobot_lift.data.synthetic import record_force_episode
    rec = ForceEpisodeRecorder.open(sys.argv[1])
    print("OPEN", flush=True)
    sys.stdin.readline()
    record_force_episode(rec, 2, 60, cameras={CAMS!r})
    rec.finalize()
    print("COMMITTED", flush=True)
    """
)


def test_adaptive_w_on_and_episode_appended_mid_training(tmp_path):
    make_vision_dataset(tmp_path / "dv", (12, 10), cameras=CAMS)
    make_force_dataset(tmp_path / "df", (2, 2), cameras=CAMS)
    trace_path, seen_path = tmp_path / "trace.jsonl", tmp_path / "seen.jsonl"
    appender = subprocess.Popen(
        [sys.executable, "-c", APPENDER, str(tmp_path / "df")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    assert appender.stdout.readline().strip() == "OPEN"
    args = lift_train_args(
        tmp_path,
        "--sampler.kind=adaptive",
        "--sampler.window=3",
        "--steps=12",
        f"--output_dir={tmp_path / 'out'}",
    )
    trainer = subprocess.Popen(
        [sys.executable, "-c", TRAINER, str(seen_path), *args],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        # Append while the trainer runs: once it has done two steps.
        deadline = time.time() + 1200  # a guard against hangs only
        while not (trace_path.exists() and len(trace_path.read_text().splitlines()) >= 2):
            assert trainer.poll() is None and time.time() < deadline, "trainer ended before step 2"
            time.sleep(0.2)
        appender.stdin.write("go\n")
        appender.stdin.flush()
        assert appender.stdout.readline().strip() == "COMMITTED"
        log = trainer.communicate(timeout=1200)[0]
        assert trainer.returncode == 0, log[-4000:]
    finally:
        appender.kill()
        trainer.kill()

    trace = read_trace(trace_path)
    assert [t["step"] for t in trace] == list(range(1, 13))

    # w_on matches the formula on the logged losses. Batch s is drawn during step s - 1 (accelerate
    # fetches one batch ahead), when the window holds the losses of steps s-4..s-2 (W = 3).
    for s, t in enumerate(trace, start=1):
        window = [u for u in trace[max(0, s - 5) : max(0, s - 2)]]
        offs = [u["loss_offline"] for u in window if "loss_offline" in u]
        ons = [u["loss_online"] for u in window if "loss_online" in u]
        if not offs or not ons:
            expected = 0.5
        else:
            l_off, l_on = sum(offs) / len(offs), sum(ons) / len(ons)
            expected = min(max(math.exp(1.5 * l_on) / (math.exp(1.5 * l_on) + math.exp(l_off)), 0.2), 0.8)
        assert t["w_on"] == pytest.approx(expected, abs=1e-9), s
        assert t["frac_online"] == sum(t["source"]) / 8
    assert logged(log, "w_on") == pytest.approx([round(t["w_on"], 3) for t in trace], abs=5e-4)

    # The episode appended mid-training: picked up without a restart, sampled in the next batch drawn.
    first_seen = next(t["step"] for t in trace if t["online_episodes"] == 3)
    new_frames = [
        t["step"] for t in trace for src, idx in zip(t["source"], t["index"]) if src == 1 and idx >= 4
    ]
    assert new_frames and min(new_frames) in (first_seen, first_seen + 1)
    assert all(t["online_frames"] == (4 if t["step"] < first_seen else 64) for t in trace)

    # source, has_force and intervention reached policy.forward, one per sample.
    seen = [json.loads(line) for line in seen_path.read_text().splitlines()]
    assert seen and all(s == {"source": [8], "has_force": [8], "intervention": [8]} for s in seen)


def test_lift_policy_end_to_end(tmp_path):
    """--policy.type=lift: the LIFT policy reports per-source losses, which the training hook feeds the sampler."""
    cams = {"wrist": (16, 16, 3)}
    make_vision_dataset(tmp_path / "dv", (12, 12), cameras=cams, state_dim=8, action_dim=7)
    make_force_dataset(tmp_path / "df", (12, 11), cameras=cams, state_dim=8, action_dim=7)
    config = Path(__file__).resolve().parents[1] / "configs/policy/lift_tiny.json"
    args = [
        a
        for a in lift_train_args(tmp_path, "--sampler.kind=adaptive", "--steps=3", "--batch_size=4")
        if a not in ACT
    ]
    out = tmp_path / "out"
    log = run_lift_train(
        [
            "--policy.type=lift",
            f"--config_path={config}",
            *args,
            f"--output_dir={out}",
            "--policy.force_lr_scale=3",
        ]
    )
    trace = read_trace(tmp_path / "trace.jsonl")
    assert [t["step"] for t in trace] == [1, 2, 3]
    assert logged(log, "loss_online") and logged(log, "loss_offline")  # from LIFT's own loss dict
    # Batches 1 and 2 were drawn before any loss; batch 3 with the losses of step 1 (window < W).
    assert [t["w_on"] for t in trace[:2]] == [0.5, 0.5]
    l_off, l_on = trace[0]["loss_offline"], trace[0]["loss_online"]
    expected = min(max(math.exp(1.5 * l_on) / (math.exp(1.5 * l_on) + math.exp(l_off)), 0.2), 0.8)
    assert trace[2]["w_on"] == pytest.approx(expected, abs=1e-9)
    assert all(t["frac_online"] == sum(t["source"]) / 4 for t in trace)

    # The optimiser saved two groups, the force path's at 3x; a resume may not change the ratio (its
    # groups and rates come from the checkpoint, so the new value would be recorded and not used).
    saved = out / "checkpoints/000003"
    groups = json.loads((saved / "training_state/optimizer_param_groups.json").read_text())
    assert [g["lr"] for g in groups] == pytest.approx([1e-3, 3e-3])  # lift_tiny.json's optimizer_lr
    resume = [f"--config_path={saved / 'pretrained_model/train_config.json'}", "--resume=true"]
    proc = subprocess.run(
        [sys.executable, "-m", "lerobot_lift.scripts.lift_train", *resume, "--policy.force_lr_scale=5"],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode != 0
    assert "force_lr_scale cannot change on resume" in proc.stderr and "asks for 5.0" in proc.stderr
