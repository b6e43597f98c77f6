"""``lerobot-rollout --strategy.type=lift_dagger``: LeRobot's DAgger strategy on a real robot, for LIFT.

LeRobot's own DAgger loop runs unchanged: keyboard or pedal controls, the AUTONOMOUS -> PAUSED ->
CORRECTING phases, intervention tagging and the teleoperator handover. LIFT adds:

- the policy runs under LeRobot's sync inference engine, which calls ``select_action`` every control
  tick: for a reactive LIFT policy that is the per-step refresh from the newest wrench;
- the robot's wrench components (``fx .. tz`` or ``wrench_names``), which LeRobot puts into
  ``observation.state`` with every other float, are taken back out into ``observation.wrench`` by
  :class:`~lerobot_lift.policy.processor_lift.LIFTWrenchFromStateStep` in the policy's preprocessor;
- corrections are recorded into D_f in LIFT's schema (float ``intervention`` and ``has_force``,
  ``observation.wrench``), one atomic episode per correction (:class:`CorrectionDataset`), where a learner
  reading the growing D_f (``lift-train --online.root=...``, ``lift-dagger --only learner``) picks them up;
- when the operator hands control back, the channel's newest verified checkpoint (if newer) is copied into
  the running policy (:func:`lerobot_lift.online.swap.swap_in_place`); one that does not fit is skipped and
  the running policy kept;
- ``input_device="teleop"``: the teleoperator's own intervention event (``TeleopEvents.IS_INTERVENTION``,
  e.g. LeRobot's gamepad) drives pause, correction and resume instead of keys.
"""

from __future__ import annotations

import logging
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import ClassVar

from lerobot.configs import PreTrainedConfig
from lerobot.inference import SyncInferenceConfig
from lerobot.rollout.configs import DAggerStrategyConfig, RolloutStrategyConfig
from lerobot.rollout.context import RolloutContext
from lerobot.rollout.strategies import dagger
from lerobot.rollout.strategies.dagger import DAggerPhase, DAggerStrategy
from lerobot.teleoperators.utils import TeleopEvents
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.cycle_timer import CycleTimer

from lerobot_lift.keys import DEFAULT_WRENCH_FRAME, WRENCH_NAMES
from lerobot_lift.online.checkpoints import CheckpointChannel
from lerobot_lift.online.swap import swap_in_place
from lerobot_lift.policy.modeling_lift import LIFTPolicy
from lerobot_lift.policy.processor_lift import (
    LIFTWrenchFromStateStep,
    insert_wrench_from_state,
)
from lerobot_lift.rollout.corrections import CorrectionDataset

logger = logging.getLogger(__name__)

INPUT_DEVICES = ("keyboard", "pedal", "teleop")

# One phase step per control tick while following the teleoperator's intervention switch.
_FOLLOW_TELEOP: dict[tuple[bool, DAggerPhase], str] = {
    (True, DAggerPhase.AUTONOMOUS): "pause_resume",
    (True, DAggerPhase.PAUSED): "correction",
    (False, DAggerPhase.CORRECTING): "correction",
    (False, DAggerPhase.PAUSED): "pause_resume",
}


@RolloutStrategyConfig.register_subclass("lift_dagger")
@dataclass
class LIFTDAggerStrategyConfig(DAggerStrategyConfig):
    """LeRobot's DAgger for LIFT: corrections into D_f, checkpoints from the project's channel."""

    # D_f is written by this strategy, not LeRobot's dataset writer: no --dataset.* flags.
    dataset_mode: ClassVar[str] = "none"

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


class LIFTDAggerStrategy(DAggerStrategy):
    """LeRobot's :class:`DAggerStrategy` recording LIFT corrections and following the checkpoint channel."""

    config: LIFTDAggerStrategyConfig

    def __init__(self, config: LIFTDAggerStrategyConfig) -> None:
        super().__init__(config)
        self.channel = CheckpointChannel(config.channel_root) if config.channel_root else None
        self.checkpoint_step = 0  # 0: the checkpoint --policy.path named
        self.rejected_steps: set[int] = set()
        self._running_config: PreTrainedConfig | None = None
        self._teleop = None

    # ----- setup --------------------------------------------------------------------------------------
    def setup(self, ctx: RolloutContext) -> None:
        """Check the policy and robot, route the wrench, open D_f; then DAgger's engine and input devices."""
        cfg = ctx.runtime.cfg
        if not isinstance(cfg.inference, SyncInferenceConfig):
            raise ValueError(
                f"lift_dagger needs --inference.type=sync (got {cfg.inference.type!r}): reactive LIFT refreshes "
                "every action from the newest wrench inside select_action, once per control tick"
            )
        policy = ctx.policy.policy
        lift = policy.get_base_model() if hasattr(policy, "get_base_model") else policy
        if not isinstance(lift, LIFTPolicy):
            raise ValueError(f"lift_dagger runs a 'lift' policy, got {type(lift).__name__}")
        split = self._route_wrench(ctx, lift.config.force_key)
        insert_wrench_from_state(ctx.policy.preprocessor, split)
        ctx.data.dataset = CorrectionDataset.open_or_create(
            self.config.online_root,
            self.config.online_repo_id,
            ctx.data.dataset_features,
            split,
            fps=cfg.fps,
            robot_type=ctx.hardware.robot_wrapper.robot_type,
            use_videos=self.config.use_videos,
            wrench_frame=self.config.wrench_frame,
            sensor_rate_hz=self.config.sensor_rate_hz,
            episode_info=lambda: {"source": "lerobot-rollout", "checkpoint_step": self.checkpoint_step},
        )
        self._running_config = PreTrainedConfig.from_pretrained(cfg.policy.pretrained_path)
        self._teleop = self._require_teleop(ctx.hardware)
        if self.config.input_device == "teleop" and not callable(
            getattr(self._teleop, "get_teleop_events", None)
        ):
            raise ValueError(
                f"input_device=teleop follows the teleoperator's intervention event, but {type(self._teleop).__name__} "
                "has no get_teleop_events(); use input_device=keyboard or pedal"
            )

        # DAggerStrategy.setup, without its --dataset.* checks.
        self._init_engine(ctx)
        if self.config.num_episodes is None:
            self.config.num_episodes = sys.maxsize  # until stopped (ESC, Ctrl-C or --duration)
        self._push_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dagger-push")
        if self.config.input_device == "keyboard":
            self._listener = dagger._init_dagger_keyboard(self._events, self.config.keyboard)
        elif self.config.input_device == "pedal":
            self._pedal_thread = dagger._init_dagger_pedal(self._events, self.config.pedal)
        self.pull_checkpoint(ctx)
        logger.info(
            "lift_dagger ready (input=%s, D_f %s with %d episodes, channel %s, checkpoint step %d)",
            self.config.input_device,
            self.config.online_root,
            ctx.data.dataset.num_episodes,
            self.config.channel_root,
            self.checkpoint_step,
        )

    def _route_wrench(self, ctx: RolloutContext, force_key: str) -> LIFTWrenchFromStateStep:
        """Put the robot's wrench components into ``observation.state`` and return the step taking them out.

        LeRobot's rollout keeps only a real robot's ``.pos`` / ``.vel`` floats in the state; the wrench
        components are added back to it, so the frames it builds carry them.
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
        state_names = list(state["names"]) if state else []
        state_names += [n for n in names if n not in state_names]
        ctx.data.dataset_features[OBS_STATE] = {
            "dtype": "float32",
            "shape": (len(state_names),),
            "names": state_names,
        }
        return LIFTWrenchFromStateStep(state_names=state_names, wrench_names=names, force_key=force_key)

    # ----- checkpoints --------------------------------------------------------------------------------
    def pull_checkpoint(self, ctx: RolloutContext) -> bool:
        """Copy the channel's newest verified checkpoint into the running policy if it is newer than ours.

        Called at setup and whenever the operator hands control back (the policy starts afresh then anyway).
        A checkpoint that fails to load is remembered and skipped; the running policy keeps running.
        """
        if self.channel is None:
            return False
        ckpt = self.channel.latest()
        if ckpt is None or ckpt.step <= self.checkpoint_step or ckpt.step in self.rejected_steps:
            return False
        try:
            self._running_config = swap_in_place(
                ctx.policy.policy,
                ctx.policy.preprocessor,
                ctx.policy.postprocessor,
                self._running_config,
                ckpt.path,
            )
        except Exception as e:  # verified files that still do not fit: keep the running policy
            self.rejected_steps.add(ckpt.step)
            logger.warning(
                "lift_dagger: checkpoint step %d not swapped in (%s); keeping step %d",
                ckpt.step,
                e,
                self.checkpoint_step,
            )
            return False
        self.checkpoint_step = ckpt.step
        logger.info("lift_dagger: running checkpoint step %d from %s", ckpt.step, ckpt.path)
        return True

    # ----- DAgger's loop hooks ------------------------------------------------------------------------
    def _tick(self, timer: CycleTimer, *, new_cycle: bool = False) -> None:
        super()._tick(timer, new_cycle=new_cycle)
        if self.config.input_device == "teleop":
            wants = bool(self._teleop.get_teleop_events().get(TeleopEvents.IS_INTERVENTION, False))
            event = _FOLLOW_TELEOP.get((wants, self._events.phase))
            if event is not None:
                self._events.request_transition(event)

    def _apply_transition(
        self, old_phase, new_phase, engine, interpolator, teleop, ctx, prev_action, timer=None
    ):
        if new_phase == DAggerPhase.AUTONOMOUS:
            self.pull_checkpoint(ctx)  # before DAgger resets the engine for the autonomous phase
        super()._apply_transition(old_phase, new_phase, engine, interpolator, teleop, ctx, prev_action, timer)
