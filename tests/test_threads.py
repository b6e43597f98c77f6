"""Issue #38 item 1: one thread rule for every process the project starts (``lerobot_lift.threads``).

The rule with injected inputs (explicit > the caller's ``OMP_NUM_THREADS`` > the cores given, capped by the
free cores, at least 1); real subprocesses: a job given one core (by ``child_env``, or by its CPU affinity)
runs torch at one thread, the caller's ``OMP_NUM_THREADS`` wins in a child, the line is said once per
process, an entry point pins at start, ``lift-dagger`` gives its children their share, an experiment step
passes the runner's count on, the evaluation thread follows the process's count, and importing the plugin
changes nothing. No timing anywhere.

Most children load ``threads.py`` by path (it imports the standard library and torch only): importing the
package takes tens of seconds on a busy machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
from lift_test_utils import paths_only_config

from lerobot_lift import threads
from lerobot_lift.threads import LOG_PREFIX, THREAD_VARS, Threads, child_env, decide, decide_threads

CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _env(**extra: str) -> dict[str, str]:
    """This environment without a thread count (the children decide by the rule), plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    return {**env, **extra}


# ----- the rule, pure ------------------------------------------------------------------------------------
def test_an_explicit_count_wins_over_the_environment_and_the_cores():
    got = decide(3, cores=8, environ={"OMP_NUM_THREADS": "2"}, load=0.0, cpu_count=8)
    assert got == Threads(3, "torch_threads=3")
    assert decide(2, environ={}, share=4, load=0.0).n == 2  # per process: not divided
    assert decide(5, explicit_name="--threads", environ={}).reason == "--threads=5"


def test_the_callers_omp_num_threads_wins_over_the_cores():
    got = decide(None, cores=8, environ={"OMP_NUM_THREADS": "2"}, load=0.0, cpu_count=8)
    assert got.n == 2 and got.reason == "OMP_NUM_THREADS=2 in the environment"
    # More than the cores given or free: the caller asked for it.
    assert decide_threads(cores=1, environ={"OMP_NUM_THREADS": "6"}, load=7.0, cpu_count=2) == 6
    assert decide_threads(cores=8, environ={"OMP_NUM_THREADS": "4,2"}, load=0.0, cpu_count=8) == 4  # nested


def _cgroup(tmp_path, membership: str, files: dict[str, str]):
    """A fake cgroup hierarchy at ``tmp_path / "fs"`` and a ``/proc/self/cgroup`` naming ``membership``."""
    for rel, text in files.items():
        (tmp_path / "fs" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "fs" / rel).write_text(text)
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "cgroup").write_text(membership)
    return threads.cpu_quota(tmp_path / "fs", tmp_path / "cgroup")


def test_a_containers_cpu_quota_is_read_from_cgroup_v2_and_v1(tmp_path):
    # v2: quota and period in microseconds, 150000 / 100000 = 1.5 cores; "max" is no quota.
    assert _cgroup(tmp_path / "a", "0::/job\n", {"job/cpu.max": "150000 100000\n"}) == 1.5
    assert _cgroup(tmp_path / "b", "0::/job\n", {"job/cpu.max": "max 100000\n"}) is None
    # A container sees its own cgroup at the root of the hierarchy.
    assert _cgroup(tmp_path / "c", "0::/\n", {"cpu.max": "100000 100000\n"}) == 1.0
    # v1: cfs_quota_us / cfs_period_us = 50000 / 100000; -1 is no quota.
    v1 = {"cpu/docker/x/cpu.cfs_quota_us": "50000\n", "cpu/docker/x/cpu.cfs_period_us": "100000\n"}
    assert _cgroup(tmp_path / "d", "4:cpu,cpuacct:/docker/x\n", v1) == 0.5
    none = {"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}
    assert _cgroup(tmp_path / "e", "1:cpu:/\n", none) is None
    assert _cgroup(tmp_path / "f", "", {}) is None  # nothing readable: no quota


def test_the_cores_given_are_capped_by_the_cpu_quota_rounded_up(monkeypatch):
    affinity = len(os.sched_getaffinity(0))
    monkeypatch.setattr(threads, "cpu_quota", lambda: 0.5)
    assert threads.given_cores() == 1
    monkeypatch.setattr(threads, "cpu_quota", lambda: affinity + 8.0)
    assert threads.given_cores() == affinity  # a quota above the affinity does not add cores
    monkeypatch.setattr(threads, "cpu_quota", lambda: None)
    assert threads.given_cores() == affinity


@pytest.mark.parametrize("value", ["", " ", "0", "-1", "two", "2.5"])
def test_an_omp_num_threads_that_is_no_count_is_passed_over(value):
    got = decide(None, cores=3, environ={"OMP_NUM_THREADS": value}, load=0.0, cpu_count=4)
    assert got.n == 3
    assert ("ignored" in got.reason) == bool(value.strip())


@pytest.mark.parametrize(
    ("cores", "cpu_count", "load", "expected"),
    [
        (2, 2, 0.05, 2),  # an idle machine: every core given
        (2, 2, 0.4, 2),  # 1.6 free rounds to 2
        (2, 2, 0.9, 1),  # another job on one of two cores
        (2, 2, 1.2, 1),
        (2, 2, 5.0, 1),  # none free: at least 1
        (8, 8, 5.6, 2),  # 2.4 free
        (1, 8, 0.0, 1),  # the cores given cap it (taskset)
        (4, 16, 2.0, 4),
        (4, 4, None, 4),  # load unknown: the cores given
    ],
)
def test_without_either_the_cores_given_capped_by_the_free_cores(cores, cpu_count, load, expected):
    got = decide(None, cores=cores, environ={}, load=load, cpu_count=cpu_count)
    assert got.n == expected
    assert f"{cores} core{'s' if cores > 1 else ''} given to this process" in got.reason


def test_a_share_divides_the_environments_count_and_the_cores_at_least_one_each():
    assert decide_threads(environ={"OMP_NUM_THREADS": "4"}, share=2) == 2
    assert decide_threads(environ={"OMP_NUM_THREADS": "4"}, share=3) == 1
    assert decide_threads(environ={"OMP_NUM_THREADS": "1"}, share=3) == 1
    assert decide_threads(cores=8, environ={}, load=0.0, cpu_count=8, share=3) == 2
    assert decide_threads(cores=2, environ={}, load=1.5, cpu_count=2, share=3) == 1
    assert "divided among 3 processes" in decide(environ={}, load=0.0, share=3).reason


def test_the_default_inputs_give_a_count_within_the_cores_given(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert 1 <= decide_threads() <= CORES


@pytest.mark.parametrize("bad", [0, -2, True, 1.5])
def test_a_count_that_is_not_a_positive_int_is_refused(bad):
    with pytest.raises(ValueError, match="must be a positive int"):
        decide(bad)
    with pytest.raises(ValueError, match="must be a positive int"):
        child_env(bad)
    with pytest.raises(ValueError, match="share must be a positive int"):
        decide(None, share=bad)


def test_child_env_sets_both_variables_on_a_copy():
    parent = {"PATH": "/bin", "OMP_NUM_THREADS": "8"}
    env = child_env(1, parent)
    assert env == {"PATH": "/bin", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    assert parent["OMP_NUM_THREADS"] == "8"
    assert decide_threads(environ=env, cores=8, load=0.0, cpu_count=8) == 1  # the rule in the child
    assert child_env(2)["PATH"] == os.environ["PATH"]


# ----- real processes ------------------------------------------------------------------------------------
PROBE = textwrap.dedent(
    f"""
    import importlib.util, json, os, sys
    spec = importlib.util.spec_from_file_location("lift_threads", {threads.__file__!r})
    rule = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rule)
    import torch
    explicit = json.loads(sys.argv[1]) if len(sys.argv) > 1 else None
    n = rule.pin_threads(explicit)
    rule.pin_threads(explicit)  # a second call, and the same count applied again: said once
    rule.apply_threads(n)
    print(json.dumps({{"torch": torch.get_num_threads(), "n": n, "env": [os.environ.get(v) for v in rule.THREAD_VARS]}}))
    """
)


def _probe(env: dict[str, str], *args: str, one_core: bool = False) -> tuple[dict, list[str]]:
    def pin_to_one_core() -> None:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

    proc = subprocess.run(
        [sys.executable, "-c", PROBE, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=pin_to_one_core if one_core else None,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith(LOG_PREFIX)]
    return json.loads(proc.stdout.strip().splitlines()[-1]), lines


def test_a_child_given_one_thread_by_child_env_runs_torch_at_one_and_says_so_once():
    out, lines = _probe(child_env(1, _env()))
    assert out == {"torch": 1, "n": 1, "env": ["1", "1"]}
    assert lines == [f"{LOG_PREFIX} 1 torch thread (OMP_NUM_THREADS=1 in the environment)"]


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_a_child_given_one_core_runs_torch_at_one_and_its_callers_omp_num_threads_wins():
    out, lines = _probe(_env(), one_core=True)  # as under `taskset -c 0`
    assert out["torch"] == 1 and out["env"] == ["1", "1"]
    assert len(lines) == 1 and "1 core given to this process" in lines[0]
    out, lines = _probe(_env(OMP_NUM_THREADS="2"), one_core=True)  # the caller's count beats the cores
    assert out["torch"] == 2 and len(lines) == 1 and "OMP_NUM_THREADS=2" in lines[0]
    out, lines = _probe(_env(OMP_NUM_THREADS="2"), "3", one_core=True)  # an explicit one beats both
    assert out["torch"] == 3 and lines == [f"{LOG_PREFIX} 3 torch threads (torch_threads=3)"]


def test_an_entry_point_pins_at_start_with_one_line():
    """A real ``python -m`` entry point (the dataset repair) run as a job given one thread."""
    proc = subprocess.run(
        [sys.executable, "-m", "lerobot_lift.data.repair", "--root=/nonexistent/lift_dataset"],
        env=child_env(1, _env()),
        capture_output=True,
        text=True,
        timeout=600,
    )
    lines = [line for line in proc.stderr.splitlines() if line.startswith(LOG_PREFIX)]
    assert lines == [f"{LOG_PREFIX} 1 torch thread (OMP_NUM_THREADS=1 in the environment)"], proc.stderr
    # Pinned first, then on to its work: it looked for the dataset, which is not there.
    assert proc.returncode != 0 and "/nonexistent/lift_dataset" in proc.stderr.split(lines[0], 1)[1]


def test_importing_the_plugin_changes_no_thread_count():
    code = textwrap.dedent(
        """
        import os, torch
        before = torch.get_num_threads()
        import lerobot_lift, lerobot_lift.threads
        from lerobot_lift.policy.configuration_lift import LIFTConfig
        assert torch.get_num_threads() == before, (before, torch.get_num_threads())
        assert not {"OMP_NUM_THREADS", "MKL_NUM_THREADS"} & set(os.environ)
        assert lerobot_lift.threads.pinned() is None
        print("ok")
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-3000:]
    assert LOG_PREFIX not in proc.stderr


# ----- where the project spawns ---------------------------------------------------------------------------
def test_lift_dagger_divides_its_count_among_the_processes_that_run(tmp_path, monkeypatch):
    from lerobot_lift.online.dagger import run_threads

    monkeypatch.setenv("OMP_NUM_THREADS", "6")
    assert run_threads(paths_only_config(tmp_path)).n == 3  # actor, learner
    evaluated = paths_only_config(tmp_path, evaluation={"every": 5})
    assert run_threads(evaluated).n == 2  # and lift-dagger's evaluation thread
    assert run_threads(evaluated, only="actor").n == 3
    assert (
        run_threads(paths_only_config(tmp_path, mode="offline", evaluation={"every": 5})).n == 6
    )  # the learner
    pinned = paths_only_config(tmp_path, torch_threads=4, evaluation={"every": 5})
    assert run_threads(pinned) == Threads(4, "torch_threads=4")  # per process
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert run_threads(evaluated).n == 1


def test_lift_daggers_children_run_at_their_share(tmp_path, monkeypatch, capsys):
    """The run's real process supervisor, its actor and learner stand-ins reporting what they were given:
    the learner by the project's rule (torch's count), the actor its environment."""
    from lerobot_lift.online import dagger

    learner_out, actor_out = tmp_path / "learner.json", tmp_path / "actor.json"
    learner = PROBE.replace("print(", f"open({str(learner_out)!r}, 'w').write(")
    actor = textwrap.dedent(
        f"""
        import json, os, pathlib, time
        learner = pathlib.Path({str(learner_out)!r})
        for _ in range(6000):  # the learner imports torch first; a guard against hangs only
            if learner.exists() and learner.read_text():
                break
            time.sleep(0.05)
        pathlib.Path({str(actor_out)!r}).write_text(json.dumps([os.environ.get(v) for v in {THREAD_VARS!r}]))
        """
    )
    cmds = {"learner": [sys.executable, "-c", learner], "actor": [sys.executable, "-c", actor]}
    monkeypatch.setattr(dagger, "commands", lambda cfg, path: cmds)
    monkeypatch.setenv("OMP_NUM_THREADS", "4")  # the caller's: 2 each for the actor and the learner
    cfg = paths_only_config(tmp_path)
    cfg.root.mkdir(parents=True)
    assert dagger._run_locked(cfg, cfg.root / "c.json", ["learner", "actor"], 0.05, []) == 0
    assert json.loads(learner_out.read_text())["torch"] == 2
    assert json.loads(actor_out.read_text()) == ["2", "2"]
    assert "OMP_NUM_THREADS=2 in the environment" in (cfg.root / "learner.log").read_text()
    # lift-dagger's own count, as its entry point pinned it, is given as it is.
    learner_out.unlink()
    actor_out.unlink()
    assert dagger._run_locked(cfg, cfg.root / "c.json", ["learner", "actor"], 0.05, [], threads=1) == 0
    assert json.loads(learner_out.read_text())["torch"] == 1
    assert json.loads(actor_out.read_text()) == ["1", "1"]


def test_an_experiment_step_gives_its_command_the_runners_count(tmp_path, monkeypatch):
    from lerobot_lift.experiments import steps

    show = [sys.executable, "-c", "import os; print('threads', os.environ.get('OMP_NUM_THREADS'))"]
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.setattr(threads, "_pinned", None)
    steps.run_logged(show, tmp_path / "unpinned.log")  # not pinned: the environment as it is
    assert "threads 7" in (tmp_path / "unpinned.log").read_text()
    monkeypatch.setattr(threads, "_pinned", (os.getpid(), 1))  # a job process pinned at its share
    steps.run_logged(show, tmp_path / "job.log")
    assert "threads 1" in (tmp_path / "job.log").read_text()


def test_the_evaluation_thread_runs_at_the_process_count():
    """``lift-dagger`` scores checkpoints in a thread of its own process: at the count it pinned."""
    import torch

    from lerobot_lift.online.progress import BackgroundEvaluation

    class Probe:
        def __init__(self):
            self.left = 1

        def due(self):
            return (0, "x") if self.left else None

        def maybe_run(self):
            self.left = 0
            return {"threads": torch.get_num_threads()}

    n = 2 if torch.get_num_threads() == 1 else 1  # not the count the process had
    said: list[str] = []
    threads.apply_threads(Threads(n, "a test"), log=said.append)  # undone by conftest after the test
    evaluation = BackgroundEvaluation(Probe())
    evaluation.poll()
    assert evaluation.finish() == {"threads": n}
    assert len(said) == 1 and said[0].startswith(f"{LOG_PREFIX} {n} torch thread")


def test_without_the_load_the_rule_gives_the_cores_whatever_the_load(monkeypatch):
    """An experiment runner's count (use_load=False) is the cores given, the same on an idle or a busy machine:
    float sums depend on the thread count, so a load-following count would train another model."""
    for load in (0.0, 7.5):
        monkeypatch.setattr(threads, "_load_average", lambda load=load: load)
        assert decide(cores=2, environ={}, cpu_count=2, use_load=False).n == 2
    assert decide(cores=2, environ={}, cpu_count=2).n == 1  # the default rule does follow it (load 7.5)
