"""``LIFTEnv``: the gymnasium env shared by the three tasks (control loop, observations, safety, rendering)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from lerobot_lift.keys import (
    ENV_AGENT_POS,
    ENV_METRICS,
    ENV_PIXELS,
    ENV_SCORE,
    ENV_WRENCH,
    ENV_WRENCH_STREAM,
)
from lerobot_lift.sim.ending import end_info
from lerobot_lift.sim.ft_sensor import WristFTSensor
from lerobot_lift.sim.layout import (
    ACTION_DIM,
    ACTION_NAMES,
    CAMERAS,
    MAX_IMAGE_SIZE,
    MIN_IMAGE_SIZE,
    OBS_TYPES,
)
from lerobot_lift.sim.mjcf import to_string
from lerobot_lift.sim.robot import EMBODIMENTS, ActionScaling, Robot, add_robot
from lerobot_lift.sim.scene import CONTROL_HZ, ShiftFlags, new_scene
from lerobot_lift.sim.tasks import TASKS, LIFTTask
from lerobot_lift.sim.tasks.base import Sim

__all__ = ["LIFTEnv", "validate_action"]

WRENCH_RANGE = (500.0, 50.0)  # N, N m: the simulated sensor saturates here, like a real one
_LIMIT = np.repeat(WRENCH_RANGE, 3)


class LIFTEnv(gym.Env):
    """MuJoCo sim of one of the paper's three tasks, at 10 Hz over a 2 ms physics step.

    Args:
        task: ``"towel_fold"``, ``"book_insertion"`` or ``"hanoi_ring"``.
        image_size: camera resolution, ``int`` (square) or ``(height, width)``.
        cameras: observed cameras, a subset of ``("wrist", "front")``; ``"wrist"`` is the paper's setup.
        obs_type: ``"pixels_agent_pos"`` (images, state, wrench) or ``"state"`` (no images: fast scripted use).
        render_mode: ``None`` or ``"rgb_array"`` (the third-person ``front`` view, for videos).
        render_size: resolution of :meth:`render`, ``int`` or ``(height, width)``.
        wrench_noise_std: white noise on the control-rate wrench: one value for forces (N; torques get
            ``0.05 m`` times it) or six values.
        wrench_offset_std: std of the per-episode sensor zero error (N, N m) that the reset tare removes.
        safety_wrench_threshold: the episode ends (``reason="safety_wrench"``) when the force norm exceeds it (N);
            ``None`` disables the stop.
        blue_towel, alt_tablecloth, purple_light, grey_book: the paper's shifted conditions.
        max_episode_steps: truncate after this many steps (``reason="time_limit"``). Leave ``None`` under
            ``gym.make``, whose ``TimeLimit`` wrapper applies the registered limit (1200 steps = 2 min).
        action_scaling: motion per step of a unit action (default 2 cm and 0.1 rad).
        embodiment: ``"robot"`` (the wrist phone camera, the F/T sensor) or ``"handheld"`` (the stage-one
            handheld device: its own camera pose and lens, no force sensor, so ``wrench`` reads zeros).
        wrench_stream: also observe ``wrench_stream``, the period's physics-rate F/T samples ``(substeps, 6)``:
            ``(50, 6)`` on the rigid tasks' 2 ms step, ``(25, 6)`` on the towel's 4 ms.
        state_with_wrench: observe the wrench inside ``agent_pos``, after the arm's state (13 values), and no
            separate ``wrench``: the layout of a robot whose F/T sensor reports float features, which is how
            LeRobot's sim robot and ``lerobot-eval`` see the env (:mod:`lerobot_lift.wrench_state`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "book_insertion",
        image_size: int | Sequence[int] = 64,
        cameras: Sequence[str] = ("wrist",),
        obs_type: str = "pixels_agent_pos",
        render_mode: str | None = None,
        render_size: int | Sequence[int] = 256,
        wrench_noise_std: float | Sequence[float] = 0.05,
        wrench_offset_std: Sequence[float] = (0.5, 0.02),
        safety_wrench_threshold: float | None = 40.0,
        blue_towel: bool = False,
        alt_tablecloth: bool = False,
        purple_light: bool = False,
        grey_book: bool = False,
        max_episode_steps: int | None = None,
        action_scaling: ActionScaling | None = None,
        embodiment: str = "robot",
        wrench_stream: bool = False,
        state_with_wrench: bool = False,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"Unknown task {task!r}; expected one of {sorted(TASKS)}.")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}.")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}.")
        cameras = tuple(cameras)
        unknown = set(cameras) - set(CAMERAS)
        if unknown or not cameras:
            raise ValueError(f"cameras must be a non-empty subset of {CAMERAS}, got {cameras}.")
        self.image_hw = _hw(image_size, "image_size")
        self.render_hw = _hw(render_size, "render_size")
        self.cameras = cameras
        self.obs_type = obs_type
        self.render_mode = render_mode
        self.noise_std = _noise_std(wrench_noise_std)
        offset_std = np.asarray(wrench_offset_std, dtype=float)
        if offset_std.shape != (2,) or (offset_std < 0).any() or not np.isfinite(offset_std).all():
            # A negative std would be silently taken as its absolute value by the random draw.
            raise ValueError(
                f"wrench_offset_std must be (force_std, torque_std), non-negative and finite, "
                f"got {wrench_offset_std!r}."
            )
        self.offset_std = (float(offset_std[0]), float(offset_std[1]))
        if safety_wrench_threshold is not None and not safety_wrench_threshold > 0:
            raise ValueError(
                f"safety_wrench_threshold must be positive or None, got {safety_wrench_threshold!r}."
            )
        self.safety_wrench_threshold = safety_wrench_threshold
        if max_episode_steps is not None and not (
            isinstance(max_episode_steps, (int, np.integer)) and max_episode_steps > 0
        ):
            # 0 would truncate every episode at its first step (a "time_limit" with no time).
            raise ValueError(f"max_episode_steps must be a positive int or None, got {max_episode_steps!r}.")
        self._max_steps = max_episode_steps
        self.flags = ShiftFlags(blue_towel, alt_tablecloth, purple_light, grey_book)
        if embodiment not in EMBODIMENTS:
            raise ValueError(f"embodiment must be one of {sorted(EMBODIMENTS)}, got {embodiment!r}.")
        self.embodiment = EMBODIMENTS[embodiment]
        self.wrench_stream = bool(wrench_stream)
        self.state_with_wrench = bool(state_with_wrench)

        self.lift_task: LIFTTask = TASKS[task](self.flags)
        self.timestep = self.lift_task.timestep
        self.n_substeps = self.lift_task.control_substeps()
        self.task = task
        self.task_description = self.lift_task.description
        self.xml = self._build_xml()
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        period = self.n_substeps * self.timestep
        self.robot = Robot(
            self.model,
            self.data,
            self.lift_task.workspace,
            period,
            action_scaling,
            grip_force=self.lift_task.grip_force,
        )
        self.ft = WristFTSensor(self.model, self.data)
        self.sim = Sim(self.model, self.data, self.robot, self.ft)
        self.lift_task.bind(self.sim)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        obs: dict[str, spaces.Space] = {}
        if obs_type == "pixels_agent_pos":
            obs[ENV_PIXELS] = spaces.Dict(
                {cam: spaces.Box(0, 255, shape=(*self.image_hw, 3), dtype=np.uint8) for cam in cameras}
            )
        limit = np.array([WRENCH_RANGE[0]] * 3 + [WRENCH_RANGE[1]] * 3, dtype=np.float32)
        low, high = self.robot.state_bounds()
        if self.state_with_wrench:
            obs[ENV_AGENT_POS] = spaces.Box(
                np.concatenate([low, -limit]).astype(np.float32),
                np.concatenate([high, limit]).astype(np.float32),
                dtype=np.float32,
            )
        else:
            obs[ENV_AGENT_POS] = spaces.Box(low, high, dtype=np.float32)
            obs[ENV_WRENCH] = spaces.Box(-limit, limit, dtype=np.float32)
        if self.wrench_stream:
            obs[ENV_WRENCH_STREAM] = spaces.Box(
                np.tile(-limit, (self.n_substeps, 1)), np.tile(limit, (self.n_substeps, 1)), dtype=np.float32
            )
        self.observation_space = spaces.Dict(obs)

        self.score = 0.0
        self.elapsed_steps = 0
        self.episode = 0  # resets so far
        self.perception_seed = 0
        self.wrench = np.zeros(6)  # last clean (noise-free) period mean, for the experts and the task rules
        self.peak_force = 0.0  # largest force norm within the last period (N): the safety stop's input
        self._stream = np.zeros((self.n_substeps, 6), dtype=np.float32)
        self._obs_wrench = np.zeros(6, dtype=np.float32)

    # ----- model --------------------------------------------------------------------------------------
    def _build_xml(self) -> str:
        root: ET.Element = new_scene(self.task, self.flags, self.lift_task.front_target, self.timestep)
        add_robot(root, self.lift_task.workspace, self.embodiment, self.n_substeps)
        self.lift_task.build(root)
        return to_string(root)

    # ----- gym API ------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        model, data, rng = self.model, self.data, self.np_random
        mujoco.mj_resetData(model, data)
        # options={"world": ...} sets the episode's world (the task's world dataclass) instead of sampling it:
        # the same seed then gives the same start relative to that world (controlled comparisons).
        world = (options or {}).get("world")
        if world is not None and not isinstance(world, self.lift_task.world_type):
            raise TypeError(
                f"options['world'] must be a {self.lift_task.world_type.__name__} for {self.task}, "
                f"got {type(world).__name__}"
            )
        pos, rpy, opening = self.lift_task.start_pose(rng, world)
        self.robot.set_pose(pos, rpy, opening)
        mujoco.mj_forward(model, data)
        self.ft.new_episode(rng, self.offset_std)
        self.ft.tare()  # hand empty and at rest: objects are still parked
        self.lift_task.place_objects()
        mujoco.mj_step(model, data, nstep=self.lift_task.settle_steps)
        now = self.ft.now()
        self._read_wrench(now, float(np.linalg.norm(now[:3])), np.tile(now, (self.n_substeps, 1)))
        self.score = 0.0
        self.elapsed_steps = 0
        self.episode += 1
        # Seeds what a scripted operator perceives this episode (its noisy estimates of the world): drawn from
        # the env's generator, so it follows reset(seed=...), and the same for every expert on the episode.
        self.perception_seed = int(self.np_random.integers(2**31))
        return self._observation(), {"is_success": False, ENV_SCORE: 0.0}

    def step(self, action):
        act = validate_action(action)
        self.lift_task.before_physics(act)
        self.robot.apply_action(act)
        self._advance()
        self.robot.hold_target()
        self.lift_task.after_physics()
        status = self.lift_task.evaluate()
        self.elapsed_steps += 1

        previous = self.score
        self.score = max(self.score, float(status.score))
        # The score also in LeRobot's float ``metrics``: its vector envs keep only those (the last value of an
        # episode is its graded score, in lerobot-eval's eval_info.json and a sim robot's ``latest``).
        info: dict[str, Any] = {
            "is_success": bool(status.success),
            ENV_SCORE: self.score,
            ENV_METRICS: {ENV_SCORE: self.score},
        }
        terminated, truncated, reason = False, False, None
        if status.success:
            terminated, reason = True, "success"
        elif status.failure is not None:
            terminated, reason = True, status.failure
        elif self.safety_wrench_threshold is not None and self.peak_force > self.safety_wrench_threshold:
            terminated, reason = True, "safety_wrench"
        elif self._max_steps is not None and self.elapsed_steps >= self._max_steps:
            truncated, reason = True, "time_limit"
        if reason is not None:
            info = end_info(info, reason)
        # The return of an episode is its graded score (lerobot-eval reports it as avg_sum_reward).
        reward = self.score - previous
        return self._observation(), reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._render("front", self.render_hw)

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    # ----- internals ----------------------------------------------------------------------------------
    def _advance(self) -> None:
        """Run one control period of physics and read the F/T sensor over it."""
        model, data, ft = self.model, self.data, self.ft
        ft.start_period()
        if ft.has_flex:  # cloth contacts are summed by hand at every physics step
            for _ in range(self.n_substeps):
                mujoco.mj_step(model, data)
                ft.add_flex_sample()
        else:
            mujoco.mj_step(model, data, nstep=self.n_substeps)
        if self.wrench_stream:
            stream = ft.period()
            self._read_wrench(stream.mean(axis=0), float(np.linalg.norm(stream[:, :3], axis=1).max()), stream)
        else:
            self._read_wrench(*ft.period_mean_and_peak())

    def _read_wrench(self, mean: np.ndarray, peak: float, stream: np.ndarray | None = None) -> None:
        """Turn a period's clean mean (and stream) into the observed reading: noise, saturation."""
        self.wrench = mean
        self.sim.wrench = mean
        self.peak_force = peak
        if not self.embodiment.has_wrench:
            self._obs_wrench = np.zeros(6, dtype=np.float32)
            if stream is not None:
                self._stream = np.zeros((self.n_substeps, 6), dtype=np.float32)
            return
        noise = self.np_random.normal(0.0, 1.0, 6) * self.noise_std if self.noise_std.any() else 0.0
        self._obs_wrench = np.minimum(np.maximum(mean + noise, -_LIMIT), _LIMIT).astype(np.float32)
        if stream is not None:
            # The stream carries the period's noise too, so the reading is exactly the stream's mean.
            self._stream = np.clip(stream + noise, -_LIMIT, _LIMIT).astype(np.float32)

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        if self.obs_type == "pixels_agent_pos":
            obs[ENV_PIXELS] = {cam: self._render(cam, self.image_hw) for cam in self.cameras}
        if self.state_with_wrench:
            obs[ENV_AGENT_POS] = np.concatenate([self.robot.agent_pos(), self._obs_wrench]).astype(np.float32)
        else:
            obs[ENV_AGENT_POS] = self.robot.agent_pos()
            obs[ENV_WRENCH] = self._obs_wrench.copy()
        if self.wrench_stream:  # at reset: the one instantaneous sample, repeated
            obs[ENV_WRENCH_STREAM] = self._stream.copy()
        return obs

    def _render(self, camera: str, hw: tuple[int, int]) -> np.ndarray:
        renderer = self._renderers.get(hw)
        if renderer is None:
            renderer = self._renderers[hw] = mujoco.Renderer(self.model, height=hw[0], width=hw[1])
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()


def validate_action(action: Any) -> np.ndarray:
    """Check an action and clip it to the unit box; raise a ``ValueError`` naming what is wrong."""
    try:
        act = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"action must be a numeric array of shape ({ACTION_DIM},), got {type(action).__name__}"
        ) from err
    if act.shape != (ACTION_DIM,):
        raise ValueError(
            f"action must have shape ({ACTION_DIM},) = {list(ACTION_NAMES)}, got shape {act.shape}"
        )
    bad = ~np.isfinite(act)
    if bad.any():
        names = [ACTION_NAMES[i] for i in np.flatnonzero(bad)]
        raise ValueError(f"action contains non-finite values in {names}: {act.tolist()}")
    return np.clip(act, -1.0, 1.0)


def _hw(size: int | Sequence[int], name: str) -> tuple[int, int]:
    hw = (int(size), int(size)) if np.isscalar(size) else tuple(int(s) for s in size)
    if len(hw) != 2 or min(hw) < MIN_IMAGE_SIZE or max(hw) > MAX_IMAGE_SIZE:
        raise ValueError(
            f"{name} must be an int or (height, width) between {MIN_IMAGE_SIZE} and {MAX_IMAGE_SIZE}, got {size!r}."
        )
    return hw


def _noise_std(std: float | Sequence[float]) -> np.ndarray:
    if np.isscalar(std):
        out = np.array([std] * 3 + [0.05 * std] * 3, dtype=float)
    else:
        out = np.asarray(std, dtype=float)
    if out.shape != (6,) or (out < 0).any() or not np.isfinite(out).all():
        raise ValueError(f"wrench_noise_std must be a non-negative float or 6 values, got {std!r}.")
    return out
