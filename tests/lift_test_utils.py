"""Test helpers: tiny LeRobotDatasets with wrench and has_force columns, built with LeRobot's own API."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]


def force_reading_policy(std: float = 0.5, **overrides):
    """The tiny LIFT (eval mode, seed 0) with its force cross attention's output projections drawn from
    N(0, std): as after post-training, force changes the actions (zero-initialised, it could not)."""
    import torch

    from lerobot_lift import LIFTPolicy
    from lerobot_lift.policy.tiny import tiny_lift_config

    torch.manual_seed(0)
    policy = LIFTPolicy(tiny_lift_config(**overrides))
    with torch.no_grad():
        for block in policy.model.force_cross_attn.values():
            block.o_proj.weight.normal_(std=std)
    return policy.eval()


def make_wrench_action_dataset(
    root: Path,
    repo_id: str = "local/lift_tiny",
    episodes: int = 3,
    length: int = 14,
    has_force: bool = True,
    image_size: int = 16,
    seed: int = 0,
):
    """A LeRobotDataset (v3.0, image columns) whose action depends on the wrench, written with LeRobot's
    own API for training tests (the recorder-written D_f of the data tests is data.synthetic.make_force_dataset)."""
    from lerobot.datasets import LeRobotDataset

    features = {
        "observation.images.wrist": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (8,), "names": [f"s{i}" for i in range(8)]},
        "observation.wrench": {
            "dtype": "float32",
            "shape": (6,),
            "names": ["fx", "fy", "fz", "tx", "ty", "tz"],
        },
        "has_force": {"dtype": "float32", "shape": (1,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    ds = LeRobotDataset.create(
        repo_id, fps=10, features=features, root=root, robot_type="lift_sim", use_videos=False
    )
    rng = np.random.default_rng(seed)
    for _ in range(episodes):
        for t in range(length):
            wrench = rng.normal(size=6).astype(np.float32) if has_force else np.zeros(6, np.float32)
            ds.add_frame(
                {
                    "observation.images.wrist": rng.integers(
                        0, 255, (image_size, image_size, 3), dtype=np.uint8
                    ),
                    "observation.state": rng.normal(size=8).astype(np.float32),
                    "observation.wrench": wrench,
                    "has_force": np.array([1.0 if has_force else 0.0], np.float32),
                    "action": np.concatenate([wrench[:3], rng.normal(size=4)]).astype(np.float32) * 0.5
                    + t / length,
                    "task": "insert the book into the shelf slot",
                }
            )
        ds.save_episode()
    ds.finalize()
    return ds


def run_cli(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run a console script of this venv; fail with its output if it exits non-zero."""
    exe = Path(sys.executable).parent / args[0]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [str(exe), *args[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    if proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
        )
    return proc


def sim_dataset(
    root: Path, task: str = "book_insertion", embodiment: str = "handheld", episodes: int = 3, seed: int = 0
):
    """Scripted-expert episodes of the sim in the LIFT schema (32 px, png frames)."""
    from lerobot_lift.scripts.lift_collect import CollectConfig, collect

    collect(
        CollectConfig(
            task=task,
            embodiment=embodiment,
            num_episodes=episodes,
            root=str(root),
            repo_id=f"local/{root.name}",
            seed=seed,
            image_size=32,
            use_videos=False,
        )
    )
    return root


def untrained_stage_one(out: Path, dataset_root: Path, **overrides):
    """A tiny LIFT policy with processors normalised by ``dataset_root``'s stats, saved as a checkpoint."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_lift import LIFTPolicy
    from lerobot_lift.policy.tiny import tiny_lift_config

    inputs = {
        "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.wrench": PolicyFeature(FeatureType.STATE, (6,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    config = tiny_lift_config(input_features=inputs, output_features=outputs, force_scale=10.0, **overrides)
    policy = LIFTPolicy(config)
    stats = LeRobotDatasetMetadata(f"local/{dataset_root.name}", root=dataset_root).stats
    pre, post = make_pre_post_processors(config, dataset_stats=stats)
    for obj in (policy, pre, post):
        obj.save_pretrained(out)
    return out


class AlwaysCorrects:
    """A corrector that takes over at every step with a still action (the hand where it is, the gripper kept
    closed: an open one would let the book fall)."""

    def reset(self) -> None:
        pass

    def step(self, env, observation, policy_action, info):
        from lerobot_lift.online.corrector import Decision
        from lerobot_lift.sim.layout import ACTION_DIM

        still = np.zeros(ACTION_DIM, np.float32)
        still[-1] = 1.0  # gripper closed
        return Decision(True, still, "test")


def run_stand_in_actor(cfg):
    """The real sim actor of ``cfg`` (``lift_dagger`` on LeRobot's sim robot: the loop, D_f, log, summary) whose
    operator takes over at every step with a still action. Returns the strategy, torn down."""

    def prepare(ctx, strategy):
        strategy._teleop._corrector = AlwaysCorrects()

    return run_sim_actor(cfg, prepare=prepare)[1]


def dagger_config(tmp_path: Path, stage_one: dict, task: str = "book_insertion", **actor):
    """A run config of the sim actor on ``stage_one`` (the ``book_stage_one`` fixture), 32 px, in ``tmp_path``."""
    from lerobot_lift.online.config import DAggerConfig

    return DAggerConfig.from_dict(
        {
            "name": "t",
            "task": task,
            "workdir": str(tmp_path / "run"),
            "offline": {"repo_id": "local/dv", "root": str(stage_one["dv"])},
            "initial_policy": str(stage_one["stage1"]),
            "env": {"image_size": 32},
            "actor": actor,
        }
    )


def paths_only_config(tmp_path: Path, **fields):
    """A DAgger config whose inputs are only paths under ``tmp_path`` (nothing made there), 32 px: for what is
    decided from the config and the work directory's files alone. ``fields`` override top-level fields."""
    from lerobot_lift.online.config import DAggerConfig

    return DAggerConfig.from_dict(
        {
            "name": "t",
            "task": "book_insertion",
            "workdir": str(tmp_path / "run"),
            "offline": {"repo_id": "local/dv", "root": str(tmp_path / "dv")},
            "initial_policy": str(tmp_path / "stage1"),
            "env": {"image_size": 32},
            **fields,
        }
    )


def run_sim_actor(cfg, stop=None, prepare=None):
    """``lift-dagger``'s actor of ``cfg`` in this process: LeRobot's rollout context on its sim robot and the
    lift_dagger strategy, set up, run and torn down. ``stop`` (a threading.Event) is the rollout's shutdown
    event; ``prepare(ctx, strategy)`` runs after setup. Returns (ctx, strategy)."""
    import threading

    import torch
    from lerobot.rollout import build_rollout_context, create_strategy

    from lerobot_lift.online.dagger import ensure_online_dataset
    from lerobot_lift.rollout.actor import rollout_config

    ensure_online_dataset(cfg)
    rc = rollout_config(cfg)
    ctx = build_rollout_context(rc, stop or threading.Event())
    strategy = create_strategy(rc.strategy)
    try:
        strategy.setup(ctx)
        if prepare is not None:
            prepare(ctx, strategy)
        torch.manual_seed(0)  # the policy's noise: as the reference loops draw it
        strategy.run(ctx)
    finally:
        strategy.teardown(ctx)
    return ctx, strategy


def by_path_imports(*modules) -> str:
    """Source for a child process that loads ``modules`` (modules of this package, in order, each importing
    only the standard library, light third-party packages or a module loaded before it) from their files,
    under their own names, binding each to its last name part: without importing the package root, which
    imports torch and LeRobot (10 s or more of CPU per process). The child checks that neither came in."""
    lines = [
        "import importlib.util as _util, sys as _sys",
        "def _load(name, path):",
        "    spec = _util.spec_from_file_location(name, path)",
        "    module = _sys.modules[name] = _util.module_from_spec(spec)",
        "    spec.loader.exec_module(module)",
        "    return module",
    ]
    for module in modules:
        lines.append(
            f"{module.__name__.rsplit('.', 1)[-1]} = _load({module.__name__!r}, {module.__file__!r})"
        )
    lines.append(
        'assert not any(m in ("torch", "lerobot") for m in _sys.modules), "imported torch or LeRobot"'
    )
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def process_state_restored():
    """Put back what a command run in this process sets for the whole process, as its own process would
    have kept to itself: the root logger (LeRobot's ``init_logging`` clears it and adds a console handler)
    and the levels it sets, the handlers of the signals LeRobot's ``ProcessSignalHandler`` takes over,
    LeRobot's checkpoint hook (the learner's publisher wraps it once per process: left in place, a later
    learner's checkpoints would go to this one's channel), accelerate's state singletons, the RNGs LeRobot
    seeds, cuDNN's flags and the environment. (tests/conftest.py's autouse fixture puts back torch's
    threads.)"""
    import logging
    import random
    import signal

    import torch
    from lerobot.scripts import lerobot_train

    root = logging.getLogger()
    saved_root = (root.handlers[:], root.level)
    saved_levels = {name: logging.getLogger(name).level for name in ("httpx", "httpx2")}
    saved_lerobot = (lerobot_train.update_last_checkpoint, lerobot_train.init_logging)
    taken = [getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT") if hasattr(signal, n)]
    saved_signals = {sig: signal.getsignal(sig) for sig in taken}
    saved_rng = (random.getstate(), np.random.get_state(), torch.get_rng_state())
    saved_cudnn = (torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic)
    saved_env = dict(os.environ)
    try:
        yield
    finally:
        lerobot_train.update_last_checkpoint, lerobot_train.init_logging = saved_lerobot
        root.handlers[:] = saved_root[0]
        root.setLevel(saved_root[1])
        for name, level in saved_levels.items():
            logging.getLogger(name).setLevel(level)
        for sig, handler in saved_signals.items():
            if handler is not None:  # None: not set from Python, nothing to put back
                signal.signal(sig, handler)
        if "accelerate.state" in sys.modules:
            from accelerate.state import AcceleratorState, GradientState

            AcceleratorState._reset_state(reset_partial_state=True)
            GradientState._reset_state()
        random.setstate(saved_rng[0])
        np.random.set_state(saved_rng[1])
        torch.set_rng_state(saved_rng[2])
        torch.backends.cudnn.benchmark, torch.backends.cudnn.deterministic = saved_cudnn
        for key in set(os.environ) - set(saved_env):
            del os.environ[key]
        os.environ.update(saved_env)


def run_learner_in_process(config: Path) -> str:
    """The DAgger learner, ``python -m lerobot_lift.online.learner --config <config>``, run to completion in
    this process (``main``), under :func:`process_state_restored`. Returns its log text: lerobot_lift's
    lines and LeRobot's (INFO and up)."""
    import io
    import logging

    from lerobot.scripts import lerobot_train

    from lerobot_lift.online import learner

    root = logging.getLogger()
    text = io.StringIO()
    capture = logging.StreamHandler(text)
    capture.setLevel(logging.INFO)
    with process_state_restored():
        init_logging = lerobot_train.init_logging

        def init_logging_captured(*args, **kwargs):
            init_logging(*args, **kwargs)  # LeRobot's console logging as the process has it, then the capture
            root.addHandler(capture)

        root.addHandler(capture)
        root.setLevel(logging.INFO)
        lerobot_train.init_logging = init_logging_captured
        learner.main(["--config", str(config)])
    return text.getvalue()


def run_entry_point_in_process(monkeypatch, entry, argv: list[str]):
    """A LeRobot console script's function (``lerobot_eval.eval_main``, ``lerobot_train.train``,
    ``lerobot_rollout.main``: what its entry point runs, with the same command line) in this process:
    ``sys.argv`` is ``argv`` (LeRobot's ``parser.wrap`` reads it), under :func:`process_state_restored`. Its
    log lines go to this process's stderr, as a subprocess's would (read them with ``capfd``). Returns what
    ``entry`` returns."""
    monkeypatch.setattr(sys, "argv", list(argv))
    with process_state_restored():
        return entry()


def tiny_act_policy(out: Path, task: str = "hanoi_ring", image_size: int = 64) -> Path:
    """A tiny randomly initialised ACT (no pretrained backbone, nothing downloaded) for the lift env of
    ``task`` at ``image_size`` px, saved to ``out`` with its processors: the ``trivial_policy`` fixture's,
    at another image size. Deterministic: the same observations give the same actions."""
    import torch
    from lerobot.configs import FeatureType
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

    env_cfg = LIFTEnvConfig(task=task, image_size=image_size)
    features = env_to_policy_features(env_cfg)
    cfg = ACTConfig(
        input_features={k: v for k, v in features.items() if v.type is not FeatureType.ACTION},
        output_features={"action": features["action"]},
        pretrained_backbone_weights=None,
        dim_model=32,
        n_heads=2,
        dim_feedforward=64,
        n_encoder_layers=1,
        n_decoder_layers=1,
        chunk_size=4,
        n_action_steps=4,
        use_vae=False,
        device="cpu",
    )
    torch.manual_seed(0)
    policy = make_policy(cfg, env_cfg=env_cfg)
    policy.save_pretrained(out)
    pre, post = make_pre_post_processors(cfg, dataset_stats=None)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


_FRESH_DISCOVERY = """
import json
import sys
from lerobot.datasets import factory
from lerobot.inference import policy_runner
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.processor import converters
from lerobot.processor.pipeline import DataProcessorPipeline
names = lambda: {
    "resolve_delta_timestamps": factory.resolve_delta_timestamps,
    "predict_chunk": policy_runner.predict_chunk,
    "_batch": policy_runner.PolicyRunner._batch,
    "PI05Config.__post_init__": PI05Config.__post_init__,
    "get_gemma_config": modeling_pi05.get_gemma_config,
    "PaliGemma": modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma,
    "PiGemma": modeling_pi05.PiGemmaForCausalLM,
    "_load_config": DataProcessorPipeline.__dict__["_load_config"],
    "_COMPLEMENTARY_KEYS": converters._COMPLEMENTARY_KEYS,
}
lerobot = names()
from lerobot.rollout.configs import RolloutStrategyConfig
from lerobot.rollout.strategies import create_strategy
known_before = "lift_dagger" in RolloutStrategyConfig.get_known_choices()
imported_before = "lerobot_lift" in sys.modules
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
assert "lerobot_lift" in sys.modules
changed = [k for k, v in names().items() if v is not lerobot[k]]
strategy_cls = RolloutStrategyConfig.get_choice_class("lift_dagger")
# An ACT flow: its config, processors, frame offsets.
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.factory import make_pre_post_processors
act = ACTConfig(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (3,))},
                output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))}, chunk_size=4, n_action_steps=4)
pre, _ = make_pre_post_processors(act)
assert pre.to_transition is converters.batch_to_transition
class Meta:
    fps = 10
    features = {"observation.state": {}, "action": {}}
offsets = factory.resolve_delta_timestamps(act, Meta())
changed_flow = [k for k, v in names().items() if v is not lerobot[k]]
# Now a LIFT policy (installs what LIFT needs), then ACT's flow again.
from lerobot_lift import LIFTPolicy
from lerobot_lift.policy.tiny import tiny_lift_config
LIFTPolicy(tiny_lift_config())
after = [k for k, v in names().items() if v is not lerobot[k]]
assert factory.resolve_delta_timestamps(act, Meta()) == offsets
# Last, so that nothing above ran after it: the strategy the discovered config makes.
strategy = create_strategy(strategy_cls())
print(json.dumps({
    "changed": changed, "changed_flow": changed_flow, "after": after,
    "known_before": known_before, "imported_before": imported_before,
    "strategy": [strategy_cls.__module__, strategy_cls.__name__, type(strategy).__name__],
}))
"""

_fresh_discovery_report: dict | None = None


def fresh_discovery_report() -> dict:
    """What LeRobot's plugin discovery (what every LeRobot command runs first) does in a fresh interpreter,
    run once per test process for the tests that read it (tests/test_compat.py, tests/test_rollout_lift.py):
    the names lerobot_lift.compat may touch, snapshotted before discovery and compared after it (``changed``),
    after an ACT flow (``changed_flow``) and after a LIFT policy is built (``after``); whether ``lift_dagger``
    was a rollout strategy before discovery (``known_before``) and the class and strategy it names after
    (``strategy``: config module, config class, strategy class)."""
    import json

    global _fresh_discovery_report
    if _fresh_discovery_report is None:
        out = subprocess.run(
            [sys.executable, "-c", _FRESH_DISCOVERY], capture_output=True, text=True, timeout=900
        )
        assert out.returncode == 0, out.stderr[-3000:]
        _fresh_discovery_report = json.loads(out.stdout.strip().splitlines()[-1])
    return _fresh_discovery_report


def wait_until_run_gone(workdir: Path, roles=("actor", "learner"), timeout: float = 1200) -> None:
    """Wait until every process of a killed ``lift-dagger`` run in ``workdir`` is gone: the run's children
    hold its workdir locks (inherited) until they exit, and a SIGKILLed process can take a moment to, so a
    restart at once would be refused as a second run (exit 3), as it should be. ``timeout``: a guard against
    hangs, not a timing."""
    import fcntl
    import time

    deadline = time.time() + timeout
    for role in roles:
        path = Path(workdir) / f"lift-dagger.{role}.lock"
        if not path.exists():
            continue
        fd = os.open(path, os.O_RDONLY)
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    fcntl.flock(fd, fcntl.LOCK_UN)
                    break
                except BlockingIOError:
                    if time.time() > deadline:
                        raise TimeoutError(f"{path} still held {timeout} s after the kill") from None
                    time.sleep(0.2)
        finally:
            os.close(fd)


def run_script_in_process(monkeypatch, capsys, script: Path, argv, forbidden) -> tuple[int, str, str]:
    """``python SCRIPT ARGV`` run in this process (its ``__main__``, its parser): (exit code, stdout, stderr),
    a ``SystemExit`` read as the interpreter reads it (an int is the code; anything else is printed, code 1).
    ``forbidden``: (module, name) pairs that start real work; calling one fails the test (a refusal that
    stopped working must fail, not run a study in the suite)."""
    import runpy

    def started(*_a, **_k):
        raise AssertionError(f"{list(argv)}: the work started")

    for module, name in forbidden:
        monkeypatch.setattr(module, name, started)
    monkeypatch.setattr(sys, "argv", [str(script), *argv])
    capsys.readouterr()
    message = ""
    try:
        runpy.run_path(str(script), run_name="__main__")
        code = 0
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
        message = "" if isinstance(exit_.code, int) or exit_.code is None else f"{exit_.code}\n"
    out, err = capsys.readouterr()
    return code, out, err + message
