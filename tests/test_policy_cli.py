"""Issue 2, test 5: `lerobot-train --policy.type=lift` trains, saves, resumes and reloads."""

import json

import pytest
import torch
from lift_test_utils import REPO_ROOT, make_wrench_action_dataset, run_cli, run_entry_point_in_process

from lerobot_lift import LIFTPolicy

pytestmark = pytest.mark.slow


def test_lerobot_train_lift_saves_resumes_and_loads(tmp_path, monkeypatch, capfd):
    """The first run is the command, in a fresh interpreter (LeRobot's plugin discovery registers the ``lift``
    type before the command line is parsed). The resume and the fine-tune from the saved path run LeRobot's
    own ``train`` (what ``lerobot-train`` runs after discovery) on their command lines, in this process."""
    from lerobot.scripts import lerobot_train

    def train_in_process(args: list[str]) -> str:
        # Data loading in this process: LeRobot's loader workers are spawned interpreters, each importing
        # LeRobot (the first run, the command's defaults, has them).
        capfd.readouterr()
        argv = ["lerobot-train", *args, "--num_workers=0"]
        run_entry_point_in_process(monkeypatch, lerobot_train.train, argv)
        out = capfd.readouterr()
        return out.out + out.err

    make_wrench_action_dataset(tmp_path / "ds", episodes=3, length=14)
    common = [
        "--dataset.repo_id=local/lift_tiny",
        f"--dataset.root={tmp_path / 'ds'}",
        "--dataset.video_backend=pyav",
        "--trackio.enable=false",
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

    monkeypatch.chdir(tmp_path)  # as the command ran: in tmp_path
    log = train_in_process([f"--config_path={ckpt / 'train_config.json'}", "--resume=true", "--steps=6"])
    assert "step:5" in log and "step:6" in log and "step:1 " not in log

    log = train_in_process(
        [
            "--discover_packages_path=lerobot_lift",
            f"--policy.path={out / 'checkpoints' / 'last' / 'pretrained_model'}",
            "--policy.push_to_hub=false",
            "--steps=2",
            "--batch_size=2",
            f"--output_dir={tmp_path / 'out2'}",
            *common,
        ]
    )
    assert "step:2" in log

    policy = LIFTPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert policy.config.paligemma_variant == "dummy" and policy.config.force_mode == "reactive"
    trained = {k: v for k, v in policy.state_dict().items() if "force_cross_attn" in k and "o_proj" in k}
    assert any(torch.count_nonzero(v) > 0 for v in trained.values())  # 6 steps moved the zero projection


def test_lerobot_eval_runs_the_reactive_lift_policy_on_the_sim(tmp_path, book_stage_one):
    """`lerobot-eval --env.type=lift` with a LIFT checkpoint: vectorised envs, reactive select_action.

    The suite's run of the command in a fresh interpreter, with LeRobot's defaults (each env in a worker
    process): plugin discovery registers the ``lift`` env and policy types before the command line is parsed.
    tests/test_sim_eval.py runs its function on every task in process. The checkpoint is the suite's shared
    untrained stage one (32 px, normalised by scripted book episodes)."""
    out = tmp_path / "eval"
    run_cli(
        [
            "lerobot-eval",
            f"--policy.path={book_stage_one['stage1']}",
            "--policy.device=cpu",
            "--env.type=lift",
            "--env.task=book_insertion",
            "--env.image_size=32",
            "--env.episode_length=30",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={out}",
        ],
        cwd=tmp_path,
    )
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and 0.0 <= overall["avg_sum_reward"] <= 1.0  # the mean graded score
    assert len(list((out / "videos").rglob("*.mp4"))) == 2
