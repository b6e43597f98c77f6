"""``lift-dagger``'s refusals that need no run: a bad config caught by the dry run, and one run per workdir.

Fast (no policy, no sim rollout), unlike the end-to-end runs of test_online_dagger.py; but for the one
undisturbed online run of the suite, ``--tiny`` from zero, at the end.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from lift_test_utils import REPO_ROOT, by_path_imports

from lerobot_lift.data import fsutil
from lerobot_lift.online import workdir_lock
from lerobot_lift.online.dagger import RESOLVED_CONFIG, WorkdirLock
from lerobot_lift.online.rollout_log import read_jsonl
from lerobot_lift.scripts import lift_dagger

PRESET = REPO_ROOT / "configs" / "dagger" / "lift.json"


def stand_in_inputs(tmp_path, dv: bool = True, policy: bool = True) -> list[str]:
    """``--set`` items naming a D_v and a stage-one policy in ``tmp_path``, present as far as the input
    check looks (the files it looks for), or absent."""
    root, stage1 = tmp_path / "dv", tmp_path / "stage1"
    if dv:
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text("{}")
    if policy:
        stage1.mkdir()
        (stage1 / "config.json").write_text("{}")
    return [
        "--set",
        f'offline={{"repo_id": "local/dv", "root": "{root}"}}',
        "--set",
        f"initial_policy={stage1}",
    ]


def dry_run(tmp_path, *sets: str) -> None:
    argv = ["--config", str(PRESET), "--dry-run", "--set", f"workdir={tmp_path / 'run'}"]
    argv += stand_in_inputs(tmp_path)
    for item in sets:
        argv += ["--set", item]
    lift_dagger.main(argv)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("learner.push_every=0", r"learner\.push_every must be a positive int, got 0"),
        ("learner.batch_size=-1", r"learner\.batch_size must be a positive int, got -1"),
        ("learner.keep_checkpoints=-2", r"learner\.keep_checkpoints must be an int >= 0"),
        ("actor.max_online_samples=0", r"actor\.max_online_samples must be a positive int or null, got 0"),
        ("actor.max_rollouts=-3", r"actor\.max_rollouts must be a positive int or null"),
        ("actor.max_online_samples=abc", r"`actor\.max_online_samples`: .*Couldn't parse 'abc' into an int"),
        ("actor.max_rollouts=many", r"`actor\.max_rollouts`: .*Couldn't parse 'many'"),
        ("actor.corrector.stall_steps=0", r"corrector\.stall_steps must be a positive int, got 0"),
        (
            "actor.corrector.min_takeover_steps=90",
            r"corrector\.min_takeover_steps \(90\) must be <= max_takeover_steps \(60\)",
        ),
        (
            "actor.corrector.safety_fraction=0",
            r"corrector\.safety_fraction must be a number > 0 \(inf: off\), got 0",
        ),
        (
            "actor.corrector.stall_motion=-0.1",
            r"corrector\.stall_motion must be a number >= 0 \(inf: off\), got -0\.1",
        ),
        ("torch_threads=0", r"torch_threads must be a positive int or null, got 0"),
        (
            'env={"image_size": 4}',
            r"env\.image_size must be an int or \[height, width\] between 8 and 640, got 4",
        ),
        ('env={"image_size": [64, 64, 3]}', r"env\.image_size must be an int or \[height, width\]"),
    ],
)
def test_dry_run_refuses_bad_budgets_and_push_every_by_name(tmp_path, capsys, override, message):
    with pytest.raises(SystemExit) as exit_info:
        dry_run(tmp_path, override)
    assert exit_info.value.code == 2
    assert re.search(message, capsys.readouterr().err, flags=re.DOTALL)
    assert not (tmp_path / "run").exists()  # refused before anything is written


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (
            "learner.stepz=3",
            r"--set learner\.stepz=3: learner has no field 'stepz' \(its fields: steps, batch_size, ",
        ),
        ("nope=1", r"--set nope=1: the run config has no field 'nope' \(its fields: name, task, "),
        ("actor.corrector.foo=1", r"--set actor\.corrector\.foo=1: actor\.corrector has no field 'foo'"),
        ("env.image_size=4", r"--set env\.image_size=4: env takes no subkeys \(set it whole, a dict as JSON"),
        ("learner.steps", r"argument --learner\.steps: expected one argument \(--set KEY=VALUE\)"),
    ],
)
def test_an_unknown_key_is_refused_naming_it_without_draccus_usage(tmp_path, capsys, override, message):
    with pytest.raises(SystemExit) as exit_info:
        dry_run(tmp_path, override)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert re.search(r"error: Invalid run config .*lift\.json: " + message, err)
    assert "--actor.corrector.handback_tol" not in err  # one error line, not draccus's usage of every field
    assert not (tmp_path / "run").exists()


def test_dry_run_of_a_valid_config_prints_the_plan(tmp_path, capsys):
    dry_run(tmp_path, "actor.max_online_samples=500", "actor.max_rollouts=null")
    out = capsys.readouterr().out
    assert "online samples 500" in out and "push every 100 learner steps" in out


@pytest.mark.parametrize("dry", [True, False], ids=["dry_run", "run"])
@pytest.mark.parametrize(("dv", "policy"), [(False, False), (False, True), (True, False)])
def test_missing_d_v_or_stage_one_policy_is_refused_naming_the_path_and_the_command(
    tmp_path, capsys, dry, dv, policy
):
    workdir = tmp_path / "run"
    argv = ["--config", str(PRESET), "--set", f"workdir={workdir}", *stand_in_inputs(tmp_path, dv, policy)]
    with pytest.raises(SystemExit) as exit_info:
        lift_dagger.main(argv + (["--dry-run"] if dry else []))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    dv_line = f"lift-dagger: offline.root {tmp_path / 'dv'} holds no dataset (no meta/info.json); make it with: lift-collect --task=book_insertion --embodiment=handheld"
    policy_line = f"lift-dagger: initial_policy {tmp_path / 'stage1'} holds no policy (no config.json); make it with: lift-train --policy.type=lift"
    lines = err.splitlines()
    assert any(line.startswith(dv_line) for line in lines) is (not dv)
    assert any(line.startswith(policy_line) for line in lines) is (not policy)
    assert lines[-1].endswith(f"lift-dagger --config {PRESET} --tiny")
    assert not workdir.exists()  # refused before any process is started or anything written


@pytest.mark.parametrize(("preset", "embodiment"), [("lift_offline", "robot"), ("pi05_offline", "handheld")])
def test_offline_preset_without_its_force_data_is_refused_naming_it_and_its_embodiment(
    tmp_path, capsys, preset, embodiment
):
    config = REPO_ROOT / "configs" / "dagger" / f"{preset}.json"
    force = tmp_path / "force"
    argv = [
        "--config",
        str(config),
        "--dry-run",
        "--set",
        f"workdir={tmp_path / 'run'}",
        *stand_in_inputs(tmp_path),
    ]
    argv += ["--set", f'offline_force_data={{"repo_id": "local/x", "root": "{force}"}}']
    with pytest.raises(SystemExit) as exit_info:
        lift_dagger.main(argv)
    assert exit_info.value.code == 2
    (line, hint) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"lift-dagger: offline_force_data.root {force} holds no dataset")
    assert (
        f"lift-collect --task=book_insertion --embodiment={embodiment} --num_episodes=40 --seed=1000" in line
    )
    assert hint.endswith("--tiny")


def test_a_non_square_camera_runs_but_a_tiny_run_of_it_is_refused_by_name(tmp_path, capsys):
    dry_run(tmp_path, 'env={"image_size": [48, 64]}')  # LIFTEnv's (height, width)
    assert "online samples" in capsys.readouterr().out
    argv = ["--config", str(PRESET), "--dry-run", "--tiny", "--set", f"workdir={tmp_path / 'tiny'}"]
    with pytest.raises(SystemExit) as exit_info:
        lift_dagger.main([*argv, "--set", 'env={"image_size": [48, 64]}'])
    assert exit_info.value.code == 2
    assert (
        "env.image_size is 48x64; lift-collect and the tiny policy record square images"
        in capsys.readouterr().err
    )


def test_dry_run_of_a_tiny_run_plans_inputs_under_the_workdir_and_the_smoke_budget(tmp_path, capsys):
    lift_dagger.main(["--config", str(PRESET), "--dry-run", "--tiny", "--set", f"workdir={tmp_path / 'run'}"])
    out = capsys.readouterr().out
    assert f"stage-one policy   {tmp_path / 'run' / 'tiny' / 'stage1'}" in out
    assert f"at {tmp_path / 'run' / 'tiny' / 'dv'}" in out
    assert "online samples 60" in out and "20 steps, batch 4" in out
    assert "--tiny: D_v (2 scripted episodes) and an untrained tiny LIFT are made" in out
    assert not (tmp_path / "run").exists()


def hold_lock(workdir, role: str) -> subprocess.Popen:
    """Another process holding the workdir's lock of ``role``; it prints READY once it holds it.

    It loads the lock module (and ``lerobot_lift.data.fsutil``, its ``flock``) by path (by_path_imports):
    importing the package root (torch, LeRobot) would cost each holder 10 s or more of CPU, minutes on a
    busy machine. The lock it holds is the real ``WorkdirLock``'s."""
    code = by_path_imports(fsutil, workdir_lock) + textwrap.dedent(
        f"""
        import time
        workdir_lock.WorkdirLock({str(workdir)!r}, {role!r}).acquire()
        print("READY", flush=True)
        time.sleep(600)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "READY"
    return proc


@pytest.mark.parametrize(("held", "only"), [("actor", "actor"), ("learner", None), ("actor", None)])
def test_second_run_on_one_workdir_is_refused_naming_the_pid(tmp_path, capsys, held, only):
    workdir = tmp_path / "run"
    holder = hold_lock(workdir, held)
    try:
        argv = ["--config", str(PRESET), "--set", f"workdir={workdir}", *stand_in_inputs(tmp_path)]
        argv += ["--only", only] if only else []
        with pytest.raises(SystemExit) as exit_info:
            lift_dagger.main(argv)
        assert exit_info.value.code == 3
        err = capsys.readouterr().err
        assert f"lift-dagger pid {holder.pid}" in err and f"lift-dagger.{held}.lock" in err
        assert not (workdir / RESOLVED_CONFIG).exists()  # refused before writing anything
        for role in ("actor", "learner"):  # all or none: a refused run holds no lock
            if role != held:
                lock = WorkdirLock(workdir, role)
                lock.acquire()
                lock.release()
    finally:
        holder.kill()
        holder.wait()


def test_lock_is_released_on_exit_and_a_dead_holders_lock_is_taken_over(tmp_path, caplog):
    workdir = tmp_path / "run"
    holder = hold_lock(workdir, "learner")
    holder.send_signal(signal.SIGKILL)  # dies holding it: the pid stays in the file
    holder.wait()
    assert (workdir / "lift-dagger.learner.lock").read_text().strip() == str(holder.pid)
    lock = WorkdirLock(workdir, "learner")
    with caplog.at_level(logging.WARNING):
        lock.acquire()
    assert f"Taking over the stale lock {lock.path} of pid {holder.pid} (not running)" in caplog.text
    lock.release()
    assert lock.path.read_text() == ""  # released: nothing stale left for the next run
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        again = WorkdirLock(workdir, "learner")
        again.acquire()
        again.release()
    assert "stale" not in caplog.text


@pytest.mark.slow
def test_tiny_run_of_the_preset_from_zero_completes_in_an_empty_workdir(tmp_path, capsys):
    """One flag, nothing prepared: D_v collected, a fresh tiny policy, both processes, the budget spent;
    the periodic evaluation (of the initial policy: its period is longer than the run) runs beside them.

    The suite's one undisturbed online run of ``lift-dagger`` to its end, so it also checks what a short online run
    records (test_online_dagger.py's, which ran this path a second time): the live progress line, D_f
    holding only corrections, with force, up to the budget and not past it, and the actor swapping forward
    to the learner's newer checkpoints between rollouts (--tiny's two DAgger rounds)."""
    workdir = tmp_path / "run"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "lerobot_lift.scripts.lift_dagger", "--config", str(PRESET), "--tiny"]
    evaluation = ["evaluation.every=100000", "evaluation.rollouts=1", "evaluation.max_steps=5"]
    proc = subprocess.run(
        [*cmd, "--interval=2", "--set", f"workdir={workdir}", *(a for e in evaluation for a in ("--set", e))],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (workdir / "tiny" / "stage1" / "config.json").is_file()
    dv = json.loads((workdir / "tiny" / "dv" / "meta" / "info.json").read_text())
    assert dv["total_episodes"] == 2
    online = json.loads((workdir / "online" / "meta" / "info.json").read_text())
    assert online["total_frames"] == 60
    assert list((workdir / "checkpoints").glob("step_*"))
    assert "60 online samples: the budget of 60 reached" in proc.stdout
    (scored,) = [json.loads(line) for line in (workdir / "evaluation.jsonl").read_text().splitlines()]
    assert scored["step"] == 0 and scored["rollouts"] == 1
    assert "evaluation: step 0 (0 samples)" in proc.stdout
    # The actor's log holds its INFO lines (LeRobot's rollout logging): the checkpoints it ran.
    assert "lift_dagger: running checkpoint step" in (workdir / "actor.log").read_text()
    # A short online run's records: only interventions, swaps to newer checkpoints.
    out = proc.stdout
    assert "online samples" in out and "w_on" in out  # the live progress line
    assert "online samples per minute" in out and "of a mean rollout" in out
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/x", root=workdir / "online")
    intervention = np.asarray(ds.hf_dataset["intervention"]).reshape(-1)
    has_force = np.asarray(ds.hf_dataset["has_force"]).reshape(-1)
    assert ds.num_frames == 60  # stopped at the budget, not past it
    assert (intervention == 1).all() and (has_force == 1).all()
    pushes = sorted(p.name for p in (workdir / "checkpoints").glob("step_*"))
    assert len(pushes) >= 2
    records = read_jsonl(workdir / "actor" / "rollouts.jsonl")
    steps = [r["checkpoint_step"] for r in records]
    assert (
        steps == sorted(steps) and max(steps) >= 5
    )  # swapped between rollouts, forward only (--tiny pushes every 5 learner steps; which one the first rollout ran depends on the learner's speed)
    assert {s for s in steps if s} <= {int(p.split("_")[1]) for p in pushes}
    assert all(r["reason"] for r in records)
    summary = json.loads((workdir / "actor" / "actor_summary.json").read_text())
    assert (
        summary["online_samples"] == ds.num_frames and summary["mean_load_s"] > 0
    )  # figures are printed above
    # Run again, finished: it says so and starts nothing (no new rollout, D_f as it was). Its main in this
    # process (the command's start is the run's above): a start of anything would show in the files below.
    rollouts = (workdir / "actor" / "rollouts.jsonl").read_text()
    capsys.readouterr()
    lift_dagger.main(["--config", str(PRESET), "--tiny", "--set", f"workdir={workdir}"])  # returns: exit 0
    assert (
        f"lift-dagger: the run in {workdir} is done (D_f holds 60 online samples of a 60 budget; "
        in capsys.readouterr().out
    )
    assert (workdir / "actor" / "rollouts.jsonl").read_text() == rollouts
    assert json.loads((workdir / "online" / "meta" / "info.json").read_text())["total_frames"] == 60
