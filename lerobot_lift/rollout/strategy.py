"""``lerobot-rollout --strategy.type=lift_dagger``: the paper's online DAgger, on a robot or LeRobot's sim robot.

The one DAgger loop of the project: ``lift-dagger``'s actor runs it on LeRobot's sim robot
(``--robot.type=sim --robot.env.type=lift``) with the sim's scripted operator as its teleoperator
(``--teleop.type=lift_sim_operator``), and a robot runs it with a person at a teleoperator. It is LeRobot's
DAgger strategy (its AUTONOMOUS -> PAUSED -> CORRECTING phases, keyboard and pedal controls, handovers and
hub upload) with what LIFT needs:

- the policy runs under LeRobot's sync engine, which calls ``select_action`` every control tick: for reactive
  LIFT the per-step refresh from the newest wrench (``--inference.type=remote``: LeRobot's policy server,
  where a reactive LIFT is served one refreshed action per tick, see docs/inference.md);
- the robot's wrench components (``fx .. tz`` or ``--strategy.wrench_names``), which LeRobot puts into
  ``observation.state`` with every float, are taken back out into ``observation.wrench`` by
  :class:`~lerobot_lift.wrench_state.LIFTWrenchFromStateStep` (a sim robot's env brings its own);
- every wrench is checked before anyone reads it (:mod:`lerobot_lift.rollout.sensor`: a dropout is held over
  a few ticks and recorded as no force, a dead sensor faults);
- ``--strategy.input_device=teleop`` follows the teleoperator's own intervention event
  (``TeleopEvents.IS_INTERVENTION``): on the tick it rises the policy stops and the correction starts, on the
  tick it falls the correction ends and the policy resumes. A teleoperator with ``review(observation,
  proposal)`` (the sim's operator) is shown the policy's proposed action before it is sent, so it can stop
  an action before it happens, as the paper's operator does;
- only corrections are recorded, into D_f in LIFT's schema (float ``intervention`` and ``has_force``,
  ``observation.wrench``), one atomic episode per correction (:class:`CorrectionDataset`), where a learner
  reading the growing D_f (``lift-train --online.root=...``, ``lift-dagger --only learner``) picks them up;
- the learner's checkpoint channel is followed (:class:`~lerobot_lift.rollout.follow.CheckpointFollower`):
  on a robot when control is handed back, on a sim robot between rollouts; an unfit checkpoint is quarantined;
- on a sim robot every episode is one rollout (:mod:`lerobot_lift.rollout.episodes`: the rollout log, the
  sample budget, DAgger rounds, films, trackio), and ticks are not held to wall-clock pace.
"""

from __future__ import annotations

import copy
import json
import logging
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from lerobot.inference import SyncInferenceConfig, commit_action, next_interpolated_action
from lerobot.processor import robot_action_to_transition
from lerobot.robots.sim_robot import SimRobot
from lerobot.rollout.configs import DAggerStrategyConfig, RolloutStrategyConfig
from lerobot.rollout.context import RolloutContext
from lerobot.rollout.strategies import dagger
from lerobot.rollout.strategies.dagger import DAggerPhase, DAggerStrategy
from lerobot.teleoperators.utils import TeleopEvents
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE, OBS_STR
from lerobot.utils.cycle_timer import CycleTimer
from lerobot.utils.feature_utils import build_dataset_frame

from lerobot_lift.compat.sim_robot import free_running_timer, local_gym_env
from lerobot_lift.data.fsutil import write_text_beside
from lerobot_lift.keys import DEFAULT_WRENCH_FRAME, WRENCH_NAMES
from lerobot_lift.online.bundle import ImageSizeMismatchError
from lerobot_lift.online.rollout_log import BUDGET_REASON, INTERRUPTED, SENSOR_FAULT, mean_rollout_s
from lerobot_lift.policy.modeling_lift import LIFTPolicy
from lerobot_lift.rollout.corrections import CorrectionDataset
from lerobot_lift.rollout.episodes import SimRollouts, sim_outcome
from lerobot_lift.rollout.follow import CheckpointFollower
from lerobot_lift.rollout.sensor import SensorFaultError, WrenchGuard
from lerobot_lift.wrench_state import (
    LIFTWrenchFromStateStep,
    find_wrench_from_state,
    insert_wrench_from_state,
    state_with_wrench_names,
)

logger = logging.getLogger(__name__)

STRATEGY_TYPE = "lift_dagger"
INFERENCE_FAULT = "inference_fault"  # the engine faulted (e.g. the policy server went away): the run stops
INPUT_DEVICES = ("keyboard", "pedal", "teleop")
SUMMARY_FILE = "actor_summary.json"


def _remote_config() -> type:
    from lerobot.inference import RemoteInferenceConfig

    return RemoteInferenceConfig


def _positive(name: str, value: Any, optional: bool = True) -> None:
    if optional and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(
            f"strategy.{name} must be a positive int{' or null' if optional else ''}, got {value!r}"
        )


@RolloutStrategyConfig.register_subclass(STRATEGY_TYPE)
@dataclass
class LIFTDAggerStrategyConfig(DAggerStrategyConfig):
    """LeRobot's DAgger for LIFT: corrections into D_f, checkpoints from the project's channel."""

    # D_f is written by this strategy, not LeRobot's dataset writer: no --dataset.* flags.
    dataset_mode: ClassVar[str] = "none"
    supports_sim_robot: ClassVar[bool] = True

    # D_f: created with the robot's cameras, state and action on first use, appended to afterwards.
    online_root: str = "outputs/lift_dagger/online"
    online_repo_id: str = "local/lift_online"
    use_videos: bool = True
    # The robot's force/torque observation features, in LIFT's order fx fy fz tx ty tz.
    wrench_names: list[str] = field(default_factory=lambda: list(WRENCH_NAMES))
    # Recorded in D_f's wrench feature: the frame the wrench is expressed in, the raw sensor rate.
    wrench_frame: str = DEFAULT_WRENCH_FRAME
    sensor_rate_hz: float | None = None
    # The checkpoint channel a learner publishes to (lerobot_lift.online.checkpoints); None: never swap.
    channel_root: str | None = None
    # Stop once D_f holds this many frames; the correction that reaches it is cut there. None: no budget.
    max_online_samples: int | None = None
    # A non-finite wrench is held over this many ticks before the sensor counts as faulted (rollout.sensor).
    sensor_hold_steps: int = 3
    # Pace every tick to --fps. None: yes on a robot, no on a sim robot (it advances only on send_action).
    realtime: bool | None = None
    # ----- sim robot only: one rollout per episode --------------------------------------------------------
    # rollouts.jsonl, films/ and actor_summary.json. None: <online_root>/../actor.
    log_dir: str | None = None
    # Stop after this many rollouts in all (across restarts). Rollout r starts the sim with seed + r.
    max_rollouts: int | None = None
    seed: int = 1000
    # Wait this long at start for the learner's first checkpoint (0: start from --policy.path at once).
    first_checkpoint_timeout_s: float = 0.0
    # DAgger rounds: once this many D_f frames were collected with one checkpoint, wait (up to
    # round_timeout_s) for a newer one before the next rollout. None: never wait.
    samples_per_checkpoint: int | None = None
    round_timeout_s: float = 600.0
    # Every K-th rollout saved as a PNG strip (front view over the wrench) in <log_dir>/films. None: off.
    film_every: int | None = None
    # Each rollout's numbers to trackio, as the run <trackio_name>-actor. None: off.
    trackio_name: str | None = None

    def __post_init__(self):
        if self.input_device not in INPUT_DEVICES:
            raise ValueError(
                f"lift_dagger input_device must be one of {list(INPUT_DEVICES)}, got {self.input_device!r}"
            )
        if self.record_autonomous:
            raise ValueError(
                "lift_dagger records corrections only (D_f, as the paper's DAgger); record_autonomous=true is "
                "LeRobot's --strategy.type=dagger"
            )
        if len(self.wrench_names) != len(WRENCH_NAMES) or len(set(self.wrench_names)) != len(
            self.wrench_names
        ):
            raise ValueError(
                f"wrench_names must be {len(WRENCH_NAMES)} distinct feature names in fx fy fz tx ty tz "
                f"order, got {self.wrench_names}"
            )
        for name in ("max_online_samples", "max_rollouts", "samples_per_checkpoint", "film_every"):
            _positive(name, getattr(self, name))
        if isinstance(self.sensor_hold_steps, bool) or not (
            isinstance(self.sensor_hold_steps, int) and self.sensor_hold_steps >= 0
        ):
            raise ValueError(
                f"strategy.sensor_hold_steps must be an int >= 0, got {self.sensor_hold_steps!r}"
            )
        for name in ("first_checkpoint_timeout_s", "round_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"strategy.{name} must be a number of seconds >= 0, got {value!r}")


class LIFTDAggerStrategy(DAggerStrategy):
    """LeRobot's :class:`DAggerStrategy` recording LIFT corrections and following the checkpoint channel."""

    config: LIFTDAggerStrategyConfig

    def __init__(self, config: LIFTDAggerStrategyConfig) -> None:
        super().__init__(config)
        self.follower: CheckpointFollower | None = None
        self.rollouts: SimRollouts | None = None
        self.guard: WrenchGuard | None = None
        self.corrections = 0  # saved this run
        self.dataset: CorrectionDataset | None = None
        self.stop_reason: str | None = None
        self._teleop: Any = None
        self._env: Any = None  # the sim's gymnasium env, where this process steps it
        self._sim = False
        self._remote = False
        self._realtime = True
        self._reviews = False
        self._probe: dict | None = None
        self._last_action: dict | None = None
        self._obs_processed: dict | None = None
        self._wants: bool | None = None
        self._started = time.time()
        self._samples_at_start = 0
        self._samples_at_load = 0

    # ----- what the rest of the project reads -----------------------------------------------------------
    @property
    def checkpoint_step(self) -> int:
        """The channel step the policy runs (0: the checkpoint ``--policy.path`` named)."""
        return self.follower.step if self.follower is not None else 0

    @property
    def rejected_steps(self) -> set[int]:
        return self.follower.rejected if self.follower is not None else set()

    # ----- setup --------------------------------------------------------------------------------------
    def setup(self, ctx: RolloutContext) -> None:
        """Check the engine, policy, robot and teleoperator, route the wrench, open D_f, follow the channel."""
        cfg = ctx.runtime.cfg
        self._remote = isinstance(cfg.inference, _remote_config())
        if not (isinstance(cfg.inference, SyncInferenceConfig) or self._remote):
            raise ValueError(
                f"lift_dagger needs --inference.type=sync or remote (got {cfg.inference.type!r}): reactive LIFT "
                "refreshes every action from the newest wrench, once per control tick"
            )
        if cfg.interpolation_multiplier != 1:
            raise ValueError(
                f"lift_dagger sends one policy action per control tick (reactive LIFT refreshes it from the "
                f"newest wrench), got --interpolation_multiplier={cfg.interpolation_multiplier}"
            )
        robot = ctx.hardware.robot_wrapper
        self._sim = isinstance(robot.inner, SimRobot)
        paced = self._remote or not self._sim  # a served policy answers in wall-clock time
        self._realtime = paced if self.config.realtime is None else self.config.realtime
        if self._remote and not self._realtime:
            raise ValueError(
                "lift_dagger over --inference.type=remote runs at --fps (the server's replies arrive in wall-clock "
                "time): drop --strategy.realtime=false"
            )
        self._teleop = self._require_teleop(ctx.hardware)
        if self.config.input_device == "teleop" and not callable(
            getattr(self._teleop, "get_teleop_events", None)
        ):
            raise ValueError(
                f"input_device=teleop follows the teleoperator's intervention event, but {type(self._teleop).__name__} "
                "has no get_teleop_events(); use input_device=keyboard or pedal"
            )
        if callable(getattr(self._teleop, "attach", None)):
            self._teleop.attach(robot)
        self._reviews = self.config.input_device == "teleop" and callable(
            getattr(self._teleop, "review", None)
        )
        if self._sim:
            self._env = local_gym_env(robot)
            if not cfg.task and robot.inner.latest is not None:
                # The sim's own instruction, as lerobot-eval prompts with it (a robot's comes from --task).
                cfg.task = str(robot.inner.latest.task[0])
                ctx.policy.inference.set_task(cfg.task)
            if self.config.smooth_handover:
                # It slides a follower between poses; the sim's actions are end-effector deltas.
                logger.info("lift_dagger: smooth handover is off on a sim robot (its actions are deltas)")
                self.config.smooth_handover = False

        lift = None
        if self._remote:
            if self.config.channel_root:
                raise ValueError(
                    "lift_dagger cannot swap checkpoints into a policy served by lerobot-policy-server: drop "
                    "--strategy.channel_root, and restart the server on the newer checkpoint"
                )
            engine = ctx.policy.inference
            steps = engine.client.capabilities.prediction_steps
            merge = engine.client.chunk_settings.get("chunk_merge")
            if steps == 1 and merge != "append":
                raise ValueError(
                    "The served policy answers each request with one refreshed action (a reactive LIFT): pass "
                    f"--inference.chunk_merge=append (got {merge!r}), or each reply is trimmed to nothing"
                )
        else:
            policy = ctx.policy.policy
            lift = policy.get_base_model() if hasattr(policy, "get_base_model") else policy
            if not isinstance(lift, LIFTPolicy):
                raise ValueError(f"lift_dagger runs a 'lift' policy, got {type(lift).__name__}")
            _check_image_sizes(lift.config, ctx.data.dataset_features)
        split = self._route_wrench(ctx, lift.config.force_key if lift is not None else None)
        self.guard = WrenchGuard(split.wrench_names, self.config.sensor_hold_steps)
        ctx.data.dataset = self.dataset = CorrectionDataset.open_or_create(
            self.config.online_root,
            self.config.online_repo_id,
            ctx.data.dataset_features,
            split,
            fps=cfg.fps,
            robot_type=robot.robot_type,
            use_videos=self.config.use_videos,
            wrench_frame=self.config.wrench_frame,
            sensor_rate_hz=self.config.sensor_rate_hz,
            episode_info=lambda: {"source": STRATEGY_TYPE, "checkpoint_step": self.checkpoint_step},
        )
        self._samples_at_start = self._samples_at_load = self._online_samples(ctx)

        # DAggerStrategy.setup, without its --dataset.* checks.
        self._init_engine(ctx)
        if self.config.num_episodes is None:
            self.config.num_episodes = sys.maxsize  # until stopped (ESC, Ctrl-C, --duration or a budget)
        self._push_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dagger-push")
        if self.config.input_device == "keyboard":
            self._listener = dagger._init_dagger_keyboard(self._events, self.config.keyboard)
        elif self.config.input_device == "pedal":
            self._pedal_thread = dagger._init_dagger_pedal(self._events, self.config.pedal)

        if self._sim:
            log_dir = self.config.log_dir or str(Path(self.config.online_root).parent / "actor")
            tracker = None
            if self.config.trackio_name:
                from lerobot_lift.online.progress import ActorTracker

                tracker = ActorTracker(self.config.trackio_name, {"strategy": _plain(self.config)})
            self.rollouts = SimRollouts(
                log_dir,
                ctx.data.dataset.recorder.meta,
                max_rollouts=self.config.max_rollouts,
                film_every=self.config.film_every,
                on_rollout=tracker,
            )
        if self.config.channel_root:
            self._probe = self._frame(
                ctx, ctx.processors.robot_observation_processor(robot.get_observation())
            )
            self.follower = CheckpointFollower(
                self.config.channel_root,
                ctx.policy.policy,
                ctx.policy.preprocessor,
                ctx.policy.postprocessor,
                copy.deepcopy(ctx.policy.policy.config),
                cfg.policy.pretrained_path,
                len(ctx.data.ordered_action_keys),
                dry_run=lambda: self._dry_run(ctx),
            )
            if self.config.first_checkpoint_timeout_s > 0 and self.follower.channel.latest() is None:
                self.follower.wait_for_newer(
                    self.config.first_checkpoint_timeout_s, lambda: self._shutdown(ctx), first=True
                )
            self._pull(ctx)
        logger.info(
            "lift_dagger ready (input=%s, %s, D_f %s with %d episodes, channel %s, checkpoint step %d)",
            self.config.input_device,
            "sim robot, free-running" if self._sim and not self._realtime else f"paced to {cfg.fps:g} Hz",
            self.config.online_root,
            ctx.data.dataset.num_episodes,
            self.config.channel_root,
            self.checkpoint_step,
        )

    def _route_wrench(self, ctx: RolloutContext, force_key: str | None) -> LIFTWrenchFromStateStep:
        """The step taking the robot's wrench components out of ``observation.state``, in the preprocessor.

        LeRobot's rollout keeps only a real robot's ``.pos`` / ``.vel`` floats in the state; the wrench
        components are added back to it, so the frames it builds carry them. A sim robot's env preprocessor
        already holds the step (its state carries the wrench).
        """
        robot = ctx.hardware.robot_wrapper
        names = list(self.config.wrench_names)
        floats = [key for key, ft in robot.observation_features.items() if ft is float]
        missing = [n for n in names if n not in floats]
        if missing:
            raise ValueError(
                f"The robot ({robot.robot_type}) reports no wrench component {missing}; its float observation "
                f"features are {floats}. Pass its force/torque feature names, in fx fy fz tx ty tz order, with "
                "--strategy.wrench_names='[...]'"
            )
        state = ctx.data.dataset_features.get(OBS_STATE)
        state_names = state_with_wrench_names(list(state["names"]) if state else [], names)
        ctx.data.dataset_features[OBS_STATE] = {
            "dtype": "float32",
            "shape": (len(state_names),),
            "names": state_names,
        }
        pre = ctx.policy.preprocessor
        present = find_wrench_from_state(pre) if pre is not None else None
        if present is not None:
            if present.state_names != state_names or present.wrench_names != names:
                raise ValueError(
                    f"The policy's preprocessor splits the wrench {present.wrench_names} out of the state "
                    f"{present.state_names}, but the robot reports the state {state_names} with the wrench {names}"
                )
            return present
        split = LIFTWrenchFromStateStep(
            state_names=state_names, wrench_names=names, force_key=force_key or ""
        )
        if pre is not None and force_key is not None:
            insert_wrench_from_state(pre, split)
        return split

    # ----- checkpoints --------------------------------------------------------------------------------
    def _pull(self, ctx: RolloutContext) -> bool:
        """Copy the channel's newest fit checkpoint into the running policy if it is newer than ours."""
        if self.follower is None or not self.follower.pull():
            return False
        self._samples_at_load = self._online_samples(ctx)
        return True

    def pull_checkpoint(self, ctx: RolloutContext) -> bool:
        """Public name of :meth:`_pull` (a robot's operator hands control back: the policy starts afresh)."""
        return self._pull(ctx)

    def _dry_run(self, ctx: RolloutContext) -> torch.Tensor:
        """One action of the live pipeline from the last observation; the policy is reset after."""
        engine = self._require_engine()
        try:
            result = engine.get_action(dict(self._probe))
        finally:
            engine.reset()
        return _action_tensor(result)

    def _between_rollouts(self, ctx: RolloutContext) -> None:
        """Sim robot: the checkpoint to run the next rollout with (DAgger rounds wait for a newer one)."""
        if self.follower is None:
            return
        round_size = self.config.samples_per_checkpoint
        if round_size and self._online_samples(ctx) - self._samples_at_load >= round_size:
            self.follower.wait_for_newer(self.config.round_timeout_s, lambda: self._shutdown(ctx))
        self._pull(ctx)

    # ----- the loop -----------------------------------------------------------------------------------
    def run(self, ctx: RolloutContext) -> None:
        """Corrections-only DAgger until a budget, ``--duration``, ESC or a stop signal ends it."""
        engine = self._require_engine()
        cfg = ctx.runtime.cfg
        robot = ctx.hardware.robot_wrapper
        timer = CycleTimer(cfg.fps) if self._realtime else free_running_timer(cfg.fps)
        engine.reset()
        self._require_interpolator().reset()
        self._events.reset()
        engine.resume()
        self._last_action = None
        start = time.perf_counter()
        reason = INTERRUPTED  # what the open rollout is logged with when the loop ends
        error: BaseException | None = None
        try:
            if self._sim and not self._begin_rollout(ctx, timer):
                return
            while True:
                if self._shutdown(ctx):
                    # A faulted engine (a lost policy server) asks for the stop itself.
                    self.stop_reason = reason = INFERENCE_FAULT if engine.failed else INTERRUPTED
                    break
                if self.corrections >= self.config.num_episodes:
                    self.stop_reason = reason = "num_episodes"
                    break
                if cfg.duration > 0 and time.perf_counter() - start >= cfg.duration:
                    logger.info("Duration limit reached (%.0fs)", cfg.duration)
                    self.stop_reason = reason = "duration"
                    break
                self._tick(timer)
                transition = self._events.consume_transition()  # keyboard or pedal
                if transition is not None:
                    self._transition(ctx, *transition, timer)
                if self._events.upload_requested.is_set():
                    self._events.upload_requested.clear()
                    self._background_push(ctx.data.dataset, cfg)
                with timer.section("observe"):
                    try:
                        raw = robot.get_observation()
                        seen = self.guard.check(raw)
                    except (SensorFaultError, ValueError, KeyError) as e:
                        reason = SENSOR_FAULT
                        raise SensorFaultError(
                            f"lift_dagger: the robot's observation is malformed: {e}"
                        ) from e
                if self.guard.faulted and self._sim:
                    logger.warning(
                        "lift_dagger: the wrench read non-finite for %d ticks; rollout ends (%s)",
                        self.guard.bad_ticks,
                        SENSOR_FAULT,
                    )
                    if not self._end_rollout(ctx, timer, SENSOR_FAULT):
                        break
                    continue
                if self._step(ctx, raw, seen, timer) == BUDGET_REASON:
                    reason = BUDGET_REASON
                    break
                if self._sim and robot.inner.episode_ended:
                    outcome = sim_outcome(robot.inner.latest)
                    if not self._end_rollout(ctx, timer, outcome[0], outcome):
                        break
                    continue
                engine.pump_query(self._obs_processed)
                timer.wait()
        except BaseException as e:
            error = e
            if reason != SENSOR_FAULT:
                reason = "error" if isinstance(e, Exception) else INTERRUPTED
            raise
        finally:
            timer.log_run_summary()
            engine.pause()
            self._close(ctx, reason)
            if error is not None:
                logger.error("lift_dagger stopped by %r; the open correction was saved", error)

    def _shutdown(self, ctx: RolloutContext) -> bool:
        return self._events.stop_recording.is_set() or ctx.runtime.shutdown_event.is_set()

    def _step(self, ctx: RolloutContext, raw: dict, seen: dict, timer: CycleTimer) -> str | None:
        """One control tick in the current phase; the budget reason if it ran out."""
        phase = self._events.phase
        proposal: dict | None = None
        reviewed = False
        self._wants = None  # this tick's switch, not read yet
        if phase == DAggerPhase.AUTONOMOUS:
            if self.guard.faulted:  # a robot's dead sensor: hold still until it reads again
                self._hold(ctx)
                return None
            with timer.section("process_obs"):
                self._obs_processed = self._process_observation_and_notify(ctx.processors, seen)
            if self._handle_warmup(ctx.runtime.cfg.use_torch_compile, timer):
                return None
            follows = self.config.input_device == "teleop"
            # An operator who judges the policy's proposal is asked after it; any other before the policy runs.
            takes = follows and not self._reviews and self._wants_control()
            if not takes:
                proposal = self._policy_action(ctx, timer)
                if proposal is None:
                    return None
                if self._reviews:
                    self._review(seen, proposal)
                    reviewed = True
                    takes = self._wants_control()
            if not takes:
                self._send_policy_action(ctx, raw, proposal)
                self._note_step(seen, intervention=False)
                return None
            self._begin_correction(ctx, timer)
            phase = DAggerPhase.CORRECTING
        if phase == DAggerPhase.CORRECTING:
            if self._reviews and not reviewed:
                proposal = self._proposal(ctx, seen)
                self._review(seen, proposal)
            if self.config.input_device == "teleop" and not self._wants_control():
                self._end_correction(ctx, timer)
                if proposal is not None:  # the operator judged it close to its plan: it is this step's
                    self._send_policy_action(ctx, raw, proposal)
                    self._note_step(seen, intervention=False)
                return None
            return self._correct(ctx, raw, seen, timer)
        self._hold(ctx)  # PAUSED
        return None

    def _policy_action(self, ctx: RolloutContext, timer: CycleTimer) -> dict | None:
        """The engine's next action as a dict of the robot's action names; None while held or starved."""
        target = next_interpolated_action(
            self._require_engine(),
            self._require_interpolator(),
            lambda: self._frame(ctx, self._obs_processed),
            hold=self._hold_fn(ctx),
            timer=timer,
        )
        if target is None:
            return None
        return {k: target[i].item() for i, k in enumerate(ctx.data.ordered_action_keys)}

    def _proposal(self, ctx: RolloutContext, seen: dict) -> dict | None:
        """During a correction, what the policy would do at this step (None: a remote engine is paused)."""
        if self._remote:
            return None
        obs_processed = ctx.processors.robot_observation_processor(seen)
        action = _action_tensor(self._require_engine().get_action(self._frame(ctx, obs_processed)))
        return {k: action[i].item() for i, k in enumerate(ctx.data.ordered_action_keys)}

    def _send_policy_action(self, ctx: RolloutContext, raw: dict, action: dict) -> None:
        robot = ctx.hardware.robot_wrapper
        with_obs = ctx.processors.robot_action_processor((action, raw))
        engine = self._require_engine()
        if commit_action(
            engine, self._require_interpolator(), lambda: robot.send_action(with_obs), hold=self._hold_fn(ctx)
        ):
            self._last_action = with_obs

    def _correct(self, ctx: RolloutContext, raw: dict, seen: dict, timer: CycleTimer) -> str | None:
        """The operator's action, sent and recorded (the frame as the robot reported it)."""
        robot = ctx.hardware.robot_wrapper
        with timer.section("process_obs"):
            self._obs_processed = ctx.processors.robot_observation_processor(raw)
        with timer.section("teleop"):
            teleop_action = self._teleop.get_action()
            processed = ctx.processors.teleop_action_processor((teleop_action, raw))
            to_send = ctx.processors.robot_action_processor((processed, raw))
        with timer.section("send"):
            robot.send_action(to_send)
        self._last_action = to_send
        self._log_telemetry(self._obs_processed, robot_action_to_transition(processed), ctx.runtime)
        with timer.section("record"):
            features = ctx.data.dataset_features
            ctx.data.dataset.add_frame(
                {
                    **build_dataset_frame(features, self._obs_processed, prefix=OBS_STR),
                    **build_dataset_frame(features, processed, prefix=ACTION),
                    "task": ctx.runtime.cfg.task,
                    "intervention": np.array([True], dtype=bool),
                }
            )
        self._note_step(seen, intervention=True)
        budget = self.config.max_online_samples
        if (
            budget is not None
            and self._online_samples(ctx) + ctx.data.dataset.recorder.pending_frames >= budget
        ):
            logger.info("lift_dagger: D_f reached its sample budget (%d frames)", budget)
            self.stop_reason = BUDGET_REASON
            return BUDGET_REASON
        return None

    def _note_step(self, seen: dict, intervention: bool) -> None:
        if self.rollouts is not None and self.rollouts.open is not None:
            wrench = np.array([seen[n] for n in self.guard.names], np.float32)
            trigger = getattr(self._teleop, "trigger", None) if intervention else None
            self.rollouts.step(self._env, wrench, intervention, trigger)

    def _hold(self, ctx: RolloutContext) -> None:
        robot = ctx.hardware.robot_wrapper
        if robot.supports_hold:
            robot.hold()
        elif self._last_action and not self._sim:
            robot.send_action(self._last_action)

    def _hold_fn(self, ctx: RolloutContext):
        robot = ctx.hardware.robot_wrapper
        return robot.hold if robot.supports_hold else None

    def _wants_control(self) -> bool:
        """The teleoperator's intervention switch, read once per tick (and again after it reviewed)."""
        if self._wants is None:
            events = self._teleop.get_teleop_events()
            self._wants = bool(events.get(TeleopEvents.IS_INTERVENTION, False))
        return self._wants

    def _review(self, seen: dict, proposal: dict | None) -> None:
        self._teleop.review(seen, proposal)
        self._wants = None

    # ----- phases -------------------------------------------------------------------------------------
    def _transition(self, ctx: RolloutContext, old: DAggerPhase, new: DAggerPhase, timer: CycleTimer) -> None:
        """A phase change and its side effects: LeRobot's handovers, a saved correction, a pulled checkpoint."""
        engine, interpolator = self._require_engine(), self._require_interpolator()
        if old == DAggerPhase.CORRECTING and new == DAggerPhase.PAUSED:
            self._save_correction("handback")
        self._apply_transition(old, new, engine, interpolator, self._teleop, ctx, self._last_action, timer)
        if new == DAggerPhase.AUTONOMOUS:
            self._last_action = None

    def _request(self, ctx: RolloutContext, event: str, timer: CycleTimer) -> None:
        self._events.request_transition(event)
        transition = self._events.consume_transition()
        if transition is not None:
            self._transition(ctx, *transition, timer)

    def _begin_correction(self, ctx: RolloutContext, timer: CycleTimer) -> None:
        """The teleoperator took control at this tick: AUTONOMOUS -> PAUSED -> CORRECTING at once."""
        self._request(ctx, "pause_resume", timer)
        self._request(ctx, "correction", timer)

    def _end_correction(self, ctx: RolloutContext, timer: CycleTimer) -> None:
        """Control handed back at this tick: the correction saved, CORRECTING -> PAUSED -> AUTONOMOUS."""
        self._request(ctx, "correction", timer)
        self._request(ctx, "pause_resume", timer)

    def _apply_transition(
        self, old_phase, new_phase, engine, interpolator, teleop, ctx, prev_action, timer=None
    ):
        if new_phase == DAggerPhase.AUTONOMOUS and not self._sim:
            self._pull(ctx)  # a robot has no episodes: the handback is where the policy starts afresh
        super()._apply_transition(old_phase, new_phase, engine, interpolator, teleop, ctx, prev_action, timer)

    def _save_correction(self, reason: str) -> None:
        dataset = self.dataset
        if dataset is None or not dataset.recorder.pending_frames:
            return
        info = {"source": STRATEGY_TYPE, "checkpoint_step": self.checkpoint_step}
        if self.rollouts is not None and self.rollouts.open is not None:
            info.update(self.rollouts.segment_info(reason))
        with self._episode_lock:
            episode = dataset.save_episode(info)
        self.corrections += 1
        self._needs_push.set()
        if self.rollouts is not None and self.rollouts.open is not None and episode is not None:
            self.rollouts.open.segments.append(episode)
        logger.info("lift_dagger: correction %d saved (%s)", self.corrections, reason)

    # ----- rollouts on a sim robot --------------------------------------------------------------------
    def _begin_rollout(self, ctx: RolloutContext, timer: CycleTimer) -> bool:
        """Start the next rollout (seeded) with the checkpoint it runs; False if the run is done."""
        if self._run_done(ctx):
            return False
        self._between_rollouts(ctx)
        if self._shutdown(ctx):
            return False
        rollout = self.rollouts.begin(self.checkpoint_step)
        ctx.hardware.robot_wrapper.inner.start_episode(seed=self.config.seed + rollout.index)
        if callable(getattr(self._teleop, "start_episode", None)):
            self._teleop.start_episode()
        self.guard.reset()
        self._events.reset()
        self.reset_control_state()
        timer.restart()
        self._require_engine().resume()
        self._last_action = None
        return True

    def _end_rollout(
        self, ctx: RolloutContext, timer: CycleTimer, reason: str, outcome: tuple | None = None
    ) -> bool:
        """Log the open rollout (its open correction saved first); start the next. False if the run is done."""
        self._save_correction(reason)
        _, score, success = outcome if outcome is not None else (reason, None, False)
        self.rollouts.finish(reason, score, success, self._online_samples(ctx), self.checkpoint_step)
        return self._begin_rollout(ctx, timer)

    def _run_done(self, ctx: RolloutContext) -> bool:
        budget = self.config.max_online_samples
        if budget is not None and self._online_samples(ctx) >= budget:
            self.stop_reason = BUDGET_REASON
            return True
        if self.rollouts is not None and self.rollouts.done():
            self.stop_reason = "max_rollouts"
            return True
        return False

    def _close(self, ctx: RolloutContext, reason: str) -> None:
        """The run ends: the open correction saved, the open rollout logged with ``reason``."""
        self._save_correction(reason)
        if self.rollouts is not None and self.rollouts.open is not None:
            robot = ctx.hardware.robot_wrapper.inner
            latest = getattr(robot, "latest", None)  # a sim robot's last step, local or on the env server
            _, score, success = sim_outcome(latest) if latest is not None else (reason, None, False)
            self.rollouts.finish(reason, score, success, self._online_samples(ctx), self.checkpoint_step)

    # ----- teardown -----------------------------------------------------------------------------------
    def teardown(self, ctx: RolloutContext) -> None:
        if self.rollouts is not None:
            try:
                self._write_summary(ctx)
            except Exception as e:  # a summary, not data
                logger.warning("lift_dagger: %s not written: %r", SUMMARY_FILE, e)
            if self.rollouts.on_rollout is not None and hasattr(self.rollouts.on_rollout, "finish"):
                self.rollouts.on_rollout.finish()
        super().teardown(ctx)

    def _write_summary(self, ctx: RolloutContext) -> None:
        """``actor_summary.json``: this run's timing (what no log holds), for ``lift-dagger``'s summary."""
        timing = self.follower.timing if self.follower is not None else None
        loading = timing.loading_s if timing else 0.0
        waiting = timing.waiting_s if timing else 0.0
        rolling = self.rollouts.rolling_s
        total = rolling + loading + waiting
        samples = self._online_samples(ctx)
        summary = {
            "next_rollout": self.rollouts.next_index,
            "online_samples": samples,
            "rolling_s": rolling,
            "loading_s": loading,
            "waiting_s": waiting,
            "round_wait_s": timing.round_wait_s if timing else 0.0,
            "waiting_fraction": (loading + waiting) / total if total else 0.0,
            "mean_rollout_s": mean_rollout_s(self.rollouts.log.records()),
            "mean_load_s": loading / max(1, timing.loads) if timing else 0.0,
            "online_samples_per_minute": (samples - self._samples_at_start)
            / max(1e-9, (time.time() - self._started) / 60),
            "sensor_dropouts": self.guard.dropped if self.guard is not None else 0,
            "stop_reason": self.stop_reason,
        }
        write_text_beside(self.rollouts.dir / SUMMARY_FILE, json.dumps(summary, indent=1))

    # ----- helpers ------------------------------------------------------------------------------------
    def _frame(self, ctx: RolloutContext, obs_processed: dict) -> dict:
        return build_dataset_frame(ctx.data.dataset_features, obs_processed, prefix=OBS_STR)

    def _online_samples(self, ctx: RolloutContext) -> int:
        return int(ctx.data.dataset.recorder.meta.total_frames)


def _action_tensor(result: Any) -> torch.Tensor:
    """The action of an engine's ``get_action`` result (a tensor, or a transition with the prediction)."""
    from lerobot.processor import policy_output_to_transition, transition_to_policy_action

    if isinstance(result, torch.Tensor):
        return result.reshape(-1)
    return transition_to_policy_action(policy_output_to_transition(result)).reshape(-1)


def _check_image_sizes(config: Any, features: dict[str, dict]) -> None:
    """Refuse cameras at another size than the policy's: pi0.5 would resize them without an error."""
    for key, ft in (config.input_features or {}).items():
        if not key.startswith(f"{OBS_IMAGES}.") or key not in features:
            continue
        trained, given = tuple(ft.shape[-2:]), tuple(features[key]["shape"][:2])
        if trained != given:
            raise ImageSizeMismatchError(
                f"The policy was trained on {trained[0]}x{trained[1]} {key!r} images but the robot's camera "
                f"gives {given[0]}x{given[1]}: set the camera (sim robot: --robot.env.image_size={trained[0]}) "
                "to the policy's size"
            )


def _plain(config: Any) -> dict[str, Any]:
    import draccus

    try:
        return draccus.encode(config)
    except Exception:
        return {}
