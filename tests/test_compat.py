"""Every LeRobot internal that lerobot_lift.compat replaces or relies on is still there, as expected.

One test per patched LeRobot area: the target exists with the parameters the replacement is written
against, the LeRobot code that should reach the replacement still looks the name up at call time (a
module global, not a name bound at import), and the patch is installed. A LeRobot release that moves
one of them fails here, not somewhere at run time.
"""

import dataclasses
import inspect
import json
import os
from pathlib import Path

import pytest
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import factory as dataset_factory
from lerobot.envs import configs as env_configs
from lerobot.policies import pi_gemma
from lerobot.policies import utils as policy_utils
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.processor import converters
from lerobot.scripts import lerobot_train
from lift_test_utils import fresh_discovery_report

from lerobot_lift.compat import datasets, pi05, train_loop, variants
from lerobot_lift.keys import LIFT_BATCH_KEYS

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "lift06_checkpoint"
PRE_JSON = "policy_preprocessor.json"


def params(fn) -> list[str]:
    return list(inspect.signature(fn).parameters)


def looks_up(fn, name: str) -> bool:
    """Whether ``fn`` reads ``name`` as a global (so replacing the module attribute reaches it)."""
    return name in inspect.unwrap(fn).__code__.co_names


def test_importing_the_plugin_changes_no_lerobot_name_and_a_non_lift_flow_sees_lerobots_originals():
    """In a fresh interpreter: LeRobot's plugin discovery imports lerobot_lift (as in every LeRobot command),
    and every name a patch of lerobot_lift.compat touches is still LeRobot's; an ACT flow (its processors,
    its frame offsets) runs on them. Once a LIFT policy is built, ACT still sees the same behaviour, and pi0.5
    and the processor loader are LeRobot's own again."""
    # The script is shared with tests/test_rollout_lift.py (one fresh interpreter for both): lift_test_utils.
    result = fresh_discovery_report()
    assert result["changed"] == [] and result["changed_flow"] == []
    # What a built LIFT policy leaves: two wrappers that serve every other policy as LeRobot's would.
    assert sorted(result["after"]) == ["_batch", "predict_chunk", "resolve_delta_timestamps"]


def test_lift_pipelines_carry_lifts_batch_keys_without_changing_lerobots_converter():
    from lerobot_lift.policy.processor_lift import make_lift_pre_post_processors
    from lerobot_lift.policy.tiny import tiny_lift_config

    before = converters._COMPLEMENTARY_KEYS
    assert isinstance(before, tuple) and looks_up(
        converters._extract_complementary_data, "_COMPLEMENTARY_KEYS"
    )
    pre, _ = make_lift_pre_post_processors(tiny_lift_config())
    keys = {"has_force": 1.0, "source": 0, "intervention": 1.0}
    batch = pre.to_output(pre.to_transition(keys))
    assert {k: batch.get(k) for k in keys} == keys and set(LIFT_BATCH_KEYS) == set(keys)
    assert converters._COMPLEMENTARY_KEYS is before and not set(LIFT_BATCH_KEYS) & set(before)
    lerobot = converters.transition_to_batch(converters.batch_to_transition(keys))
    assert not set(keys) & set(lerobot)  # LeRobot's own converter still drops them


def test_processor_config_loading_is_wrapped_while_lift_checks_and_lerobots_after():
    from lerobot.processor.pipeline import DataProcessorPipeline

    from lerobot_lift.compat import processor

    original = processor._LEROBOT_LOAD_CONFIG
    assert isinstance(original, classmethod)
    assert params(original.__func__) == ["cls", "model_id", "config_filename", "hub_download_kwargs"]
    # from_pretrained looks the classmethod up at call time, then builds the steps from what it returned.
    assert looks_up(DataProcessorPipeline.from_pretrained, "_load_config")
    assert DataProcessorPipeline.__dict__["_load_config"] is original
    seen = []
    with processor.checked_configs(lambda config, where: seen.append((sorted(config), where))):
        assert DataProcessorPipeline.__dict__["_load_config"].__func__ is processor._load_config
        with processor.checked_configs(lambda config, where: None):  # re-entrant
            pass
        DataProcessorPipeline._load_config.__func__(DataProcessorPipeline, str(FIXTURE), PRE_JSON, {})
    assert seen == [(sorted(json.loads((FIXTURE / PRE_JSON).read_text())), str(FIXTURE / PRE_JSON))]
    assert DataProcessorPipeline.__dict__["_load_config"] is original


def test_datasets_resolve_delta_timestamps():
    original = datasets.LEROBOT_RESOLVE_DELTA_TIMESTAMPS
    assert params(original) == ["cfg", "ds_meta", "rename_map"]
    assert original.__module__ == "lerobot.datasets.factory"
    for caller in (dataset_factory.make_dataset, dataset_factory.make_train_eval_datasets):
        assert looks_up(caller, "resolve_delta_timestamps"), caller.__name__
    assert params(datasets.resolve_delta_timestamps) == params(original)


def test_pi05_takes_the_extra_sizes_only_inside_variant_sizes():
    assert params(pi05.LEROBOT_PI05_POST_INIT) == ["self"]
    assert pi05.LEROBOT_PI05_POST_INIT.__qualname__ == "PI05Config.__post_init__"
    assert params(variants._original_get_gemma_config) == ["variant"]
    assert variants._original_get_gemma_config.__module__ == modeling_pi05.__name__
    assert looks_up(modeling_pi05.PI05Pytorch.__init__, "get_gemma_config")
    expert_init = modeling_pi05.PaliGemmaWithExpertModel.__init__
    for name in ("PaliGemmaForConditionalGenerationWithPiGemma", "PiGemmaForCausalLM"):
        assert looks_up(expert_init, name), name
    assert params(pi_gemma.PaliGemmaForConditionalGenerationWithPiGemma.__init__) == ["self", "config"]
    assert params(pi_gemma.PiGemmaForCausalLM.__init__) == ["self", "config", "kwargs"]
    lerobot = (PI05Config.__post_init__, modeling_pi05.get_gemma_config, modeling_pi05.PiGemmaForCausalLM)
    with pi05.variant_sizes(), pi05.variant_sizes():
        assert PI05Config.__post_init__ is pi05.pi05_post_init
        assert modeling_pi05.get_gemma_config is variants.get_gemma_config
        assert modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma is pi05.VariantPaliGemma
        assert modeling_pi05.PiGemmaForCausalLM is pi05.VariantPiGemmaForCausalLM
    assert (
        PI05Config.__post_init__,
        modeling_pi05.get_gemma_config,
        modeling_pi05.PiGemmaForCausalLM,
    ) == lerobot
    with pytest.raises(ValueError):  # outside: LeRobot's pi0.5 takes only its own sizes
        PI05Config(paligemma_variant="dummy", action_expert_variant="dummy")


def test_train_config_resolves_its_command_line_in_one_method():
    # BuiltInProcess overrides it: validate() must still reach it, and resume must go through it.
    assert params(TrainPipelineConfig._resolve_pretrained_from_cli) == ["self"]
    assert looks_up(TrainPipelineConfig.validate, "_resolve_pretrained_from_cli")
    assert looks_up(TrainPipelineConfig._resolve_pretrained_from_cli, "_resolve_resume_checkpoint")
    assert "checkpoint_path" in {f.name for f in dataclasses.fields(TrainPipelineConfig) if not f.init}


def test_train_loop_names_lift_train_swaps():
    train = lerobot_train.train.__wrapped__  # train_loop.run calls it without the CLI parser
    assert params(train) == ["cfg"]
    expected = {
        "make_train_eval_datasets": ["cfg"],
        "compute_sampler_state": ["step", "num_frames", "batch_size", "num_processes"],
        "save_checkpoint": [
            "checkpoint_dir",
            "step",
            "cfg",
            "policy",
            "optimizer",
            "scheduler",
            "preprocessor",
            "postprocessor",
            "accelerator",
            "ema",
        ],
        "update_policy": [
            "train_metrics",
            "policy",
            "batch",
            "optimizer",
            "grad_clip_norm",
            "accelerator",
            "lr_scheduler",
            "lock",
            "sample_weighter",
            "ema",
        ],
        "EpisodeAwareSampler": [
            "dataset_from_indices",
            "dataset_to_indices",
            "episode_indices_to_use",
            "drop_n_first_frames",
            "drop_n_last_frames",
            "shuffle",
            "seed",
            "absolute_to_relative_idx",
        ],
        "make_pre_post_processors": ["policy_cfg", "pretrained_path", "pretrained_revision", "kwargs"],
    }
    assert set(expected) == set(train_loop.HOOKABLE)
    for name, names in expected.items():
        target = getattr(lerobot_train, name)
        got = params(target.__init__)[1:] if isinstance(target, type) else params(target)
        assert got == names, name
    # Where the loop calls them: train itself, and make_dataloaders for the sampler and its state.
    for name in (
        "make_train_eval_datasets",
        "save_checkpoint",
        "update_policy",
        "update_last_checkpoint",
        "make_pre_post_processors",
    ):
        assert looks_up(train, name), name
    for name in ("EpisodeAwareSampler", "compute_sampler_state"):
        assert looks_up(lerobot_train.make_dataloaders, name), name
    # On resume the loop reads the sampler's epoch (our samplers provide it).
    assert looks_up(train, "set_epoch") and looks_up(train, "state_dict")


def test_train_loop_checkpoint_publisher_target():
    assert params(lerobot_train.update_last_checkpoint) == ["checkpoint_dir"]


def test_lerobot_helpers_lift_calls():
    """Not patched, but private: pi0.5's loss reduction, the legacy SigLIP rename, the gym settings."""
    assert params(modeling_pi05._reduce_training_rtc_loss) == ["losses", "loss_mask", "reduction"]
    assert params(policy_utils.rename_legacy_vision_model_keys) == ["module", "state_dict", "prefix", "args"]
    assert params(modeling_pi05.PI05Policy._convert_openpi_state_dict) == ["self", "state_dict"]
    assert params(env_configs._gym_settings) == [
        "config",
        "control_mode",
        "state_names",
        "action_names",
        "instruction",
    ]


def test_dagger_strategy_internals_lift_dagger_builds_on():
    """Not patched: ``lift_dagger`` subclasses LeRobot's DAggerStrategy, runs its own corrections loop with
    DAgger's phases, transitions, input devices, push and teardown, and dispatches through LeRobot's engine
    helpers; a change to any of these needs a look."""
    from lerobot.inference import commit_action, next_interpolated_action
    from lerobot.rollout.strategies import core, dagger

    from lerobot_lift.rollout.strategy import LIFTDAggerStrategy, LIFTDAggerStrategyConfig

    assert issubclass(LIFTDAggerStrategy, dagger.DAggerStrategy)
    assert params(dagger.DAggerStrategy._apply_transition) == params(LIFTDAggerStrategy._apply_transition)
    assert params(dagger.DAggerStrategy._apply_transition) == [
        "self",
        "old_phase",
        "new_phase",
        "engine",
        "interpolator",
        "teleop",
        "ctx",
        "prev_action",
        "timer",
    ]
    assert params(dagger._init_dagger_keyboard) == params(dagger._init_dagger_pedal) == ["events", "cfg"]
    assert [p.value for p in dagger.DAggerPhase] == ["autonomous", "paused", "correcting"]
    events = dagger.DAggerEvents()
    events.request_transition("pause_resume")
    assert events.consume_transition() == (dagger.DAggerPhase.AUTONOMOUS, dagger.DAggerPhase.PAUSED)
    for name in ("stop_recording", "upload_requested", "reset", "phase"):
        assert hasattr(events, name), name
    strategy = LIFTDAggerStrategy(LIFTDAggerStrategyConfig())
    for name in ("_background_push", "teardown", "_needs_push", "_episode_lock", "_push_executor", "_events"):
        assert hasattr(strategy, name), name
    for name in ("_init_engine", "_process_observation_and_notify", "_handle_warmup", "reset_control_state"):
        assert callable(getattr(core.RolloutStrategy, name)), name
    assert params(next_interpolated_action)[:3] == ["engine", "interpolator", "obs_frame"]
    assert params(commit_action)[:3] == ["engine", "interpolator", "send"]
    # What DAggerStrategy.setup does; LIFTDAggerStrategy.setup does the same but _require_dataset_cfg (and
    # the episode duration of record_autonomous, which lift_dagger refuses). A change here needs a look.
    assert set(dagger.DAggerStrategy.setup.__code__.co_names) >= {
        "_init_engine",
        "_require_dataset_cfg",
        "ThreadPoolExecutor",
        "_init_dagger_keyboard",
        "_init_dagger_pedal",
        "estimate_max_episode_seconds",
    }


def test_sim_robot_internals_the_sim_operator_and_the_films_read(tmp_path):
    """``compat.sim_robot.local_gym_env``: the gymnasium env LeRobot's SimRobot steps (``SimRobot._env._envs[0]``);
    ``start_episode`` takes a seed; ``latest`` carries the episode's metrics."""
    import numpy as np
    from lerobot.robots.sim_robot import SimRobot, SimRobotConfig

    from lerobot_lift.compat.sim_robot import local_gym_env
    from lerobot_lift.sim.env import LIFTEnv
    from lerobot_lift.sim.lerobot_env import LIFTEnvConfig

    assert "seed" in params(SimRobot.start_episode)
    robot = SimRobot(
        SimRobotConfig(env=LIFTEnvConfig(task="book_insertion", image_size=16), calibration_dir=tmp_path)
    )
    try:
        robot.connect()
        env = local_gym_env(robot)
        assert isinstance(env.unwrapped, LIFTEnv)
        robot.start_episode(seed=3)
        robot.send_action(dict.fromkeys(robot.action_features, 0.0))
        assert env.unwrapped.elapsed_steps == 1
        assert float(np.asarray(robot.latest.metrics["score"]).reshape(-1)[0]) == env.unwrapped.score
        assert robot.latest.task == ("insert the book into the shelf slot",)
    finally:
        robot.disconnect()
    assert local_gym_env(object()) is None


def test_the_free_running_timer_keeps_lerobots_cadence_statistics_and_never_sleeps(monkeypatch):
    from lerobot.utils import cycle_timer

    from lerobot_lift.compat.sim_robot import free_running_timer

    slept = []
    monkeypatch.setattr(cycle_timer, "precise_sleep", lambda s: slept.append(s))
    timer = free_running_timer(10)
    for _ in range(5):
        timer.tick()
        timer.wait()
    assert slept == [] and timer.snapshot().ticks == 5
    paced = cycle_timer.CycleTimer(1)
    paced.tick()
    paced.wait()  # the stock timer sleeps out the rest of its 1 s tick
    assert len(slept) == 1


def test_video_backend_fallback_warning_is_said_once_in_one_line(monkeypatch, caplog, capsys):
    """LeRobot's pyav fallback warning: its logger and wording are what compat.video filters."""
    import logging

    from lerobot.utils import import_utils

    from lerobot_lift.compat import video

    import_module, find_spec = import_utils.importlib.import_module, import_utils.importlib.util.find_spec

    def no_ffmpeg(name, *args, **kwargs):  # torchcodec installed, its FFmpeg libraries not
        if name.startswith("torchcodec"):
            raise RuntimeError(
                "Could not load libtorchcodec.\n" + "Traceback (most recent call last):\n" * 100
            )
        return import_module(name, *args, **kwargs)

    monkeypatch.setattr(
        import_utils.importlib.util,
        "find_spec",
        lambda name, *a: object() if name == "torchcodec" else find_spec(name, *a),
    )
    monkeypatch.setattr(import_utils.importlib, "import_module", no_ffmpeg)
    logger = logging.getLogger(video.LEROBOT_BACKEND_LOGGER)
    logger.removeFilter(video._FILTER)  # as a fresh process: an earlier command in this one may have added it
    assert import_utils.get_safe_default_video_backend.__module__ == video.LEROBOT_BACKEND_LOGGER
    with caplog.at_level(logging.WARNING):
        assert import_utils.get_safe_default_video_backend() == "pyav"
    assert any(video.LEROBOT_FALLBACK_TEXT in r.getMessage().lower() for r in caplog.records)

    capsys.readouterr()  # what LeRobot's warning printed (through any handler an earlier test left) is not ours
    monkeypatch.setattr(video, "torchcodec_can_decode", lambda: False)
    monkeypatch.delenv(video.ENV_VAR, raising=False)
    video.quiet_video_backend.cache_clear()
    try:
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            assert video.quiet_video_backend() == "pyav"
            assert video.quiet_video_backend() == "pyav"
            assert import_utils.get_safe_default_video_backend() == "pyav"
        assert not caplog.records  # LeRobot's repeat is dropped
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and "install FFmpeg" in lines[0] and "pyav" in lines[0]
        assert os.environ[video.ENV_VAR] == "pyav"
        video.quiet_video_backend.cache_clear()  # a child process: inherits the answer, says nothing
        assert video.quiet_video_backend() == "pyav" and not capsys.readouterr().err
    finally:
        logger.removeFilter(video._FILTER)
        video.quiet_video_backend.cache_clear()


@pytest.fixture
def fresh_video_setup(monkeypatch):
    """This process as a fresh one sees the commands' video set-up (``compat.video.quiet_video_backend``) not
    yet run: its environment variables unset and its cache cleared; what the set-up sets is put back after
    (the variables, the cache, LeRobot's logger filter)."""
    import logging

    from lerobot_lift.compat import video

    for var in (video.SVT_LOG_VAR, video.ENV_VAR):  # unset here as in a fresh process, and again after
        monkeypatch.setenv(var, "")
        monkeypatch.delenv(var)
    logger = logging.getLogger(video.LEROBOT_BACKEND_LOGGER)
    had_filter = video._FILTER in logger.filters
    video.quiet_video_backend.cache_clear()
    yield
    video.quiet_video_backend.cache_clear()
    if not had_filter:
        logger.removeFilter(video._FILTER)


def test_the_commands_keep_svt_av1s_per_episode_banner_off(tmp_path, fresh_video_setup, capfd):
    """LeRobot's default encoder (libsvtav1) prints its banner per video unless SVT_LOG lowers its level.

    In this process: SVT-AV1 reads SVT_LOG as each encoder starts, so one process shows both, a video encoded
    as a fresh process would (no SVT_LOG, the commands' set-up not run), then one after the set-up. What the
    set-up sets for the process is put back after (the environment, its cache, LeRobot's logger filter)."""
    import numpy as np
    from lerobot.datasets.video_utils import encode_video_frames
    from PIL import Image

    from lerobot_lift.compat import video

    def encode(name: str) -> str:
        frames = tmp_path / name
        frames.mkdir()
        for i in range(3):
            Image.fromarray(np.full((224, 224, 3), 40 * i, np.uint8)).save(frames / f"frame-{i:06d}.png")
        capfd.readouterr()
        encode_video_frames(frames, tmp_path / f"{name}.mp4", fps=10)
        out = capfd.readouterr()
        return out.out + out.err

    runs = {"plain": encode("plain")}
    video.quiet_video_backend()
    runs["quiet"] = encode("quiet")
    assert "Svt[info]" in runs["plain"]  # the banner the commands silence is really there
    assert "Svt" not in runs["quiet"]


def test_the_policy_servers_runner_is_wrapped_where_it_predicts_and_batches():
    """``compat.serving``: LeRobot's server calls ``predict_chunk`` (by its name in ``policy_runner``) with the
    policy first, and builds each request's batch in ``PolicyRunner._batch``; a LIFT policy wraps both."""
    from lerobot.inference import policy_runner, prediction

    from lerobot_lift import LIFTPolicy
    from lerobot_lift.policy.tiny import tiny_lift_config

    assert params(prediction.predict_chunk)[:3] == ["policy", "postprocessor", "prepared"]
    assert looks_up(policy_runner.PolicyRunner.predict, "predict_chunk")
    assert looks_up(policy_runner.PolicyRunner.predict, "_batch")
    assert params(policy_runner.PolicyRunner._batch) == ["self", "observation"]
    LIFTPolicy(tiny_lift_config())
    assert policy_runner.predict_chunk.__wrapped__ is prediction.predict_chunk
    assert getattr(policy_runner.PolicyRunner._batch, "__lift_serving__", False)


def test_the_commands_keep_ffmpegs_per_video_info_lines_off(tmp_path, fresh_video_setup, capfd):
    """LeRobot gives FFmpeg's log back to FFmpeg's own printer after each video, which prints at INFO: a
    faststart mp4 says "moving the moov atom" per episode. The commands' set-up lowers FFmpeg's level.

    In this process: FFmpeg's level is the process's, at FFmpeg's default (INFO) in a fresh one, as it is set
    here first; a video before the set-up, then one after. The set-up's environment, cache and logger filter
    are put back after; FFmpeg's level stays at errors, where any command run in this process leaves it."""
    import av
    import numpy as np
    from lerobot.datasets import video_utils

    from lerobot_lift.compat import video

    assert "restore_default_callback" in inspect.getsource(video_utils)  # why the level must be FFmpeg's own

    def encode(path) -> str:
        capfd.readouterr()
        video_utils.av.logging.restore_default_callback()  # what LeRobot's encoders do after each video
        with av.open(str(path), "w", format="mp4", options={"movflags": "faststart"}) as out:
            stream = out.add_stream("libx264", rate=10)
            stream.width = stream.height = 32
            stream.pix_fmt = "yuv420p"
            for _ in range(3):
                frame = av.VideoFrame.from_ndarray(np.zeros((32, 32, 3), np.uint8), format="rgb24")
                out.mux(stream.encode(frame))
            out.mux(stream.encode())
        return capfd.readouterr().err

    video_utils.av.logging.set_libav_level(video_utils.av.logging.INFO)  # FFmpeg's own default
    plain = encode(tmp_path / "plain.mp4")  # the commands' set-up not run
    video.quiet_video_backend()
    quiet = encode(tmp_path / "quiet.mp4")
    assert "moov atom" in plain  # the line this test is about, without the set-up
    assert "moov atom" not in quiet and "@ 0x" not in quiet
    assert (tmp_path / "quiet.mp4").stat().st_size > 0
