"""Issue 2, test 5: `lerobot-train --policy.type=lift` trains, saves, resumes and reloads."""

import json

import pytest
import torch
from lift_test_utils import REPO_ROOT, make_force_dataset, run_cli

from lerobot_lift import LIFTPolicy

pytestmark = pytest.mark.slow


def test_lerobot_train_lift_saves_resumes_and_loads(tmp_path):
    make_force_dataset(tmp_path / "ds", episodes=3, length=14)
    common = [
        "--dataset.repo_id=local/lift_tiny",
        f"--dataset.root={tmp_path / 'ds'}",
        "--dataset.video_backend=pyav",
        "--wandb.enable=false",
        "--log_freq=1",
    ]
    out = tmp_path / "out"
    first = run_cli(
        [
            "lerobot-train",
            "--policy.type=lift",  # the type, then the tiny sizes from our config file
            f"--config_path={REPO_ROOT / 'configs/policy/lift_tiny.json'}",
            "--steps=4",
            "--batch_size=2",
            "--save_freq=2",
            f"--output_dir={out}",
            *common,
        ],
        cwd=tmp_path,
    )
    log = first.stdout + first.stderr
    assert "loss_reactive" in log and "step:4" in log
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((ckpt / "config.json").read_text())["type"] == "lift"
    assert (out / "checkpoints" / "000002").is_dir() and (out / "checkpoints" / "000004").is_dir()

    resumed = run_cli(
        ["lerobot-train", f"--config_path={ckpt / 'train_config.json'}", "--resume=true", "--steps=6"], cwd=tmp_path
    )
    log = resumed.stdout + resumed.stderr
    assert "step:5" in log and "step:6" in log and "step:1 " not in log

    finetuned = run_cli(
        [
            "lerobot-train",
            "--discover_packages_path=lerobot_lift",
            f"--policy.path={out / 'checkpoints' / 'last' / 'pretrained_model'}",
            "--policy.push_to_hub=false",
            "--steps=2",
            "--batch_size=2",
            f"--output_dir={tmp_path / 'out2'}",
            *common,
        ],
        cwd=tmp_path,
    )
    assert "step:2" in finetuned.stdout + finetuned.stderr

    policy = LIFTPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert policy.config.paligemma_variant == "dummy" and policy.config.force_mode == "reactive"
    trained = {k: v for k, v in policy.state_dict().items() if "force_cross_attn" in k and "o_proj" in k}
    assert any(torch.count_nonzero(v) > 0 for v in trained.values())  # 6 steps moved the zero projection
