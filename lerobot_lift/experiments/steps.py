"""Resumable experiment steps: each is skipped when its output exists, so a rerun resumes.

The data and training steps run the console scripts (``lift-collect``, ``lift-train``, ``lift-dagger``) as
subprocesses, one log file each, as one would by hand; scoring runs in process and keeps every result in
a :class:`ScoreCache`, so a checkpoint is never scored twice.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from lerobot_lift.data import fsutil
from lerobot_lift.online.evaluate import EVAL_SEED, evaluate_checkpoint
from lerobot_lift.online.rollout_log import read_jsonl
from lerobot_lift.threads import child_env, pinned

IMAGE_SIZE = 64  # px, the wrist camera of the sim experiments: a 3-4 mm offset is a pixel or two at 32
MAX_STEPS = 200  # control steps per rollout (the scripted experts finish well inside it)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def console_script(name: str) -> str:
    """The path of this environment's console script ``name`` (e.g. ``lift-train``)."""
    return str(Path(sys.executable).parent / name)


def run_logged(cmd: Sequence[str], logfile: Path) -> None:
    """Run ``cmd`` offline with its output appended to ``logfile``; exit with the log's tail if it fails.

    The command runs at this process's torch threads where it pinned them (:mod:`lerobot_lift.threads`):
    a job given one thread starts its ``lift-train`` with one."""
    log(" ".join(cmd[:3]) + " ... (log: " + str(logfile) + ")")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
    if (threads := pinned()) is not None:
        env = child_env(threads, env)
    with open(logfile, "a") as f:
        rc = subprocess.run(list(cmd), stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    if rc != 0:
        tail = "\n".join(logfile.read_text(errors="replace").splitlines()[-30:])
        raise SystemExit(f"{cmd[0]} failed ({rc}); last lines of {logfile}:\n{tail}")


def frames_of(root: Path) -> int:
    """Frames of the dataset at ``root``."""
    return int(json.loads((root / "meta" / "info.json").read_text())["total_frames"])


def collected_marker(root: Path) -> Path:
    """Written beside a dataset once ``lift-collect`` has returned: the dataset is whole."""
    return root.parent / f"{root.name}.collected.json"


def _move_aside(path: Path, why: str) -> None:
    """Rename ``path`` to ``path.interrupted.K`` (the first K free): kept, never deleted."""
    k = 0
    while (aside := path.parent / f"{path.name}.interrupted.{k}").exists():
        k += 1
    os.replace(path, aside)
    log(f"{path} {why}: moved to {aside}")


def collect(
    task: str,
    embodiment: str,
    root: Path,
    repo_id: str,
    episodes: int,
    seed: int,
    logs: Path,
    image_size: int = IMAGE_SIZE,
) -> None:
    """``lift-collect`` scripted-expert episodes (png frames) into ``root``, unless it finished there.

    A dataset is created before its first episode, so one left by a killed collection looks like a
    finished one with fewer episodes; it is moved aside (its frames kept, the path logged) and the
    collection rerun, which, being seeded, gives the dataset an uninterrupted run would have. Two
    processes asking for one dataset take turns (a lock beside it): the second finds it finished.
    """
    root.parent.mkdir(parents=True, exist_ok=True)
    with fsutil.exclusive(root.parent / f".{root.name}.collect.lock", on_wait=log):
        marker = collected_marker(root)
        if marker.exists():
            return
        info = root / "meta" / "info.json"
        if info.exists() and json.loads(info.read_text()).get("total_episodes") == episodes:
            # Finished before the marker existed (every expert episode kept): mark it, do not redo it.
            fsutil.write_text_beside(marker, json.dumps({"episodes": episodes}))
            return
        if root.exists():
            _move_aside(root, "was left by an interrupted collection; collecting again")
        run_logged(
            [
                console_script("lift-collect"),
                f"--task={task}",
                f"--embodiment={embodiment}",
                f"--num_episodes={episodes}",
                f"--root={root}",
                f"--repo_id={repo_id}",
                f"--seed={seed}",
                f"--image_size={image_size}",
                "--use_videos=false",
            ],
            logs / f"collect_{root.name}.log",
        )
        fsutil.write_text_beside(marker, json.dumps({"episodes": episodes, "frames": frames_of(root)}))


CHECKPOINTS_PER_RUN = 4  # a killed training run resumes from its last quarter, not from step 0


def _checkpoint_step(step_dir: Path) -> int | None:
    """The step LeRobot recorded in a checkpoint directory (None: not a whole checkpoint)."""
    record = step_dir / "training_state" / "training_step.json"
    if not (step_dir / "pretrained_model" / "train_config.json").is_file() or not record.is_file():
        return None
    try:
        return int(json.loads(record.read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def last_checkpoint(out: Path) -> Path | None:
    """The newest whole checkpoint of a ``lift-train`` run in ``out`` (None: none yet).

    LeRobot points ``last`` at a checkpoint once it is saved, by unlinking and relinking: with ``last``
    missing or broken, the newest step directory is whole if an older one shows it was not the first
    save (a kill during the first save leaves a lone, partial one).
    """
    ckpts = out / "checkpoints"
    last = ckpts / "last"
    if _checkpoint_step(last) is not None:
        return last
    dirs = sorted(d for d in ckpts.iterdir() if d.name.isdigit()) if ckpts.is_dir() else []
    if len(dirs) >= 2 and _checkpoint_step(dirs[-1]) is not None:
        return dirs[-1]
    return None


def trained_step(out: Path) -> int:
    """The step of the newest whole checkpoint a ``lift-train`` run in ``out`` saved (0: none)."""
    ckpt = last_checkpoint(out)
    step = _checkpoint_step(ckpt) if ckpt is not None else None
    return step or 0


def train_policy(
    out: Path,
    config: Path,
    repo_id: str,
    root: Path,
    *,
    steps: int,
    seed: int,
    logfile: Path,
    policy: Mapping[str, Any] | None = None,
    batch_size: int = 16,
) -> Path:
    """``lift-train`` of a new ``lift`` policy (``config``, e.g. ``configs/policy/lift_tiny.json``) on one
    dataset for ``steps``; ``policy`` overrides its fields. Returns the final checkpoint.

    A run that reached ``steps`` is not retrained. One killed part way resumes from its newest whole
    checkpoint (LeRobot's ``--resume``, exact: the sampler and RNG states are saved with it); one killed
    before its first checkpoint is moved aside (its log kept) and started again. Two processes asking for
    one run take turns (a lock beside it): the second finds it finished.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    with fsutil.exclusive(out.parent / f".{out.name}.train.lock", on_wait=log):
        done = trained_step(out)
        if done < steps:
            if done:
                log(f"resuming {out} from step {done} of {steps}")
                # The checkpoint's config names the paths it was trained with; these are where they are now.
                cmd = [
                    console_script("lift-train"),
                    f"--config_path={last_checkpoint(out) / 'pretrained_model' / 'train_config.json'}",
                    "--resume=true",
                    f"--output_dir={out}",
                    f"--dataset.root={root}",
                    "--trackio.enable=false",
                ]
            else:
                if out.exists():
                    _move_aside(out, "holds no whole checkpoint (killed before its first); training again")
                cmd = [
                    console_script("lift-train"),
                    "--policy.type=lift",
                    f"--config_path={config}",
                    f"--dataset.repo_id={repo_id}",
                    f"--dataset.root={root}",
                    "--dataset.video_backend=pyav",
                    f"--steps={steps}",
                    f"--seed={seed}",
                    f"--save_freq={max(1, steps // CHECKPOINTS_PER_RUN)}",
                    f"--batch_size={batch_size}",
                    *(f"--policy.{key}={value}" for key, value in (policy or {}).items()),
                    f"--output_dir={out}",
                    f"--log_freq={max(1, min(100, steps // 5))}",  # a short run still logs its loss
                    "--trackio.enable=false",
                    "--num_workers=0",
                ]
            run_logged(cmd, logfile)
            if (reached := trained_step(out)) != steps:
                raise SystemExit(f"lift-train in {out} ended at step {reached}, not {steps}: see {logfile}")
        final = last_checkpoint(out)
        assert final is not None
        last = out / "checkpoints" / "last"
        if final != last:  # `last` lost to a kill between LeRobot's unlink and relink: restored
            last.unlink(missing_ok=True)
            last.symlink_to(final.name)
        drop_resume_points(out)
        return last / "pretrained_model"


def drop_resume_points(out: Path) -> None:
    """Delete a finished run's checkpoints before its last: they were kept only to resume from."""
    final = (out / "checkpoints" / "last").resolve()
    for step_dir in (out / "checkpoints").iterdir():
        if step_dir.is_dir() and not step_dir.is_symlink() and step_dir.resolve() != final:
            shutil.rmtree(step_dir)


def dagger_finished(workdir: Path, online: bool, online_samples: int, steps: int) -> bool:
    """Online: the actor has spent the sample budget; offline: the learner has reached its steps."""
    if online:
        summary = workdir / "actor" / "actor_summary.json"
        return summary.exists() and json.loads(summary.read_text())["online_samples"] >= online_samples
    return learner_step(workdir) >= steps


def learner_step(workdir: Path) -> int:
    """The step of the learner's last checkpoint in ``workdir`` (0: none yet)."""
    last = workdir / "learner" / "checkpoints" / "last"
    return int(last.resolve().name) if last.exists() else 0


def run_dagger(
    preset: Path, sets: Mapping[str, Any], logfile: Path, interval: float = 30, only: str | None = None
) -> None:
    """``lift-dagger`` on a preset (``configs/dagger/*.json``) with ``sets`` overriding its fields."""
    args = [console_script("lift-dagger"), f"--config={preset}", f"--interval={interval:g}"]
    args += [f"--only={only}"] if only else []
    args += [f"--set={key}={json.dumps(value)}" for key, value in sets.items()]
    run_logged(args, logfile)


def checkpoints_with_samples(workdir: Path) -> list[tuple[int, int, Path]]:
    """(learner step, online samples it had trained on, checkpoint path) for every published checkpoint."""
    trace = {
        int(r["step"]): int(r.get("online_frames", 0)) for r in read_jsonl(workdir / "learner_trace.jsonl")
    }
    out = []
    for ckpt in sorted((workdir / "checkpoints").glob("step_*")):
        step = int(ckpt.name.split("_")[1])
        out.append((step, trace.get(step, max(trace.values(), default=0)), ckpt / "pretrained_model"))
    return out


class ScoreCache:
    """Evaluation results by key (e.g. ``"lift@300"``), kept in a JSON file: each is computed once.

    ``eval_seed``: the first evaluation episode every result of this cache is scored from (rollout i meets
    episode ``eval_seed + i``; :func:`lerobot_lift.online.evaluate.eval_seed`). A result scored from other
    episodes is never reused: it is not copied to another key, and a key holding one is refused by name.
    """

    def __init__(self, path: Path, max_steps: int = MAX_STEPS, eval_seed: int = EVAL_SEED):
        self.path = path
        self.max_steps = max_steps
        self.eval_seed = eval_seed
        self.results: dict[str, dict[str, Any]] = {}
        if path.exists():
            try:
                self.results = json.loads(path.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"{path} is not a score cache ({e}); remove it to score again.") from e
            if not isinstance(self.results, dict):
                raise ValueError(
                    f"{path} is not a score cache (a JSON object by key); remove it to score again."
                )

    def score(
        self, key: str, checkpoint: Path, task: str, overrides: Mapping[str, Any], n: int, **env: Any
    ) -> dict[str, Any]:
        """``n`` evaluation rollouts of ``checkpoint`` (``overrides`` on its config, ``env`` LIFTEnv kwargs).

        The same checkpoint, overrides, env and ``n`` under another key (the stage-one point of every
        variant that shares a force mode) is copied, not rolled out again: the episodes are the same.
        """
        fields: list[Any] = [str(checkpoint), task, dict(overrides), env, n, self.max_steps]
        if self.eval_seed != EVAL_SEED:  # the shared episodes keep the signature they had before the option
            fields.append(self.eval_seed)
        signature = json.dumps(fields, sort_keys=True)
        if key in self.results and (was := _scored_from(self.results[key])) != self.eval_seed:
            raise ValueError(
                f"{self.path}: {key} was scored on the evaluation episodes from {was}, this run scores on "
                f"those from {self.eval_seed} (per_seed_episodes differs): give another --out, or move the "
                "file aside to score again"
            )
        if key not in self.results:
            same = [r for r in self.results.values() if r.get("signature") == signature]
            if same:
                self.results[key] = dict(same[0])
                return self.results[key]
            res = evaluate_checkpoint(
                checkpoint,
                task,
                {"image_size": IMAGE_SIZE, **env},
                n_rollouts=n,
                overrides=dict(overrides),
                max_steps=self.max_steps,
                seed=self.eval_seed,
            )
            self.results[key] = {**res.to_dict(), "signature": signature}
            log(f"  {key}: score {res.mean_score:.2f}, success {res.success_rate:.0%} ({res.seconds:.0f} s)")
        return self.results[key]

    def save(self) -> None:
        fsutil.write_text_beside(self.path, json.dumps(self.results, indent=1), durable=True)


def _scored_from(result: Mapping[str, Any]) -> int:
    """The first evaluation episode a cached result was scored from: its signature's seventh field, where it
    has one (the shared episodes' signature, and one from before signatures were kept, have none)."""
    try:
        fields = json.loads(result["signature"])
    except (KeyError, TypeError, ValueError):
        return EVAL_SEED
    return fields[6] if isinstance(fields, list) and len(fields) > 6 else EVAL_SEED


@contextlib.contextmanager
def wall_time_on_failure(base: Path, start: float) -> Iterator[None]:
    """Add the time since ``start`` to ``base``'s wall time when the block raises (an interrupted or refused
    invocation); a block that finishes adds its own, with its total, at its end."""
    try:
        yield
    except BaseException:
        add_wall_time(base, time.time() - start)
        raise


def add_wall_time(base: Path, seconds: float) -> float:
    """Wall time summed over the invocations that built ``base`` (a resumed run skips finished steps)."""
    path = base / "wall_time.json"
    total = (json.loads(path.read_text())["seconds"] if path.exists() else 0.0) + seconds
    fsutil.write_text_beside(path, json.dumps({"seconds": total}), durable=True)
    return total
