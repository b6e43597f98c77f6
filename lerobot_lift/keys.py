"""Every key and feature name LIFT puts on the wire, defined once (as LeRobot's ``lerobot.utils.constants``).

LeRobot's own names (``OBS_STATE``, ``OBS_IMAGES``, ``ACTION``, ``TASK``) are used where they exist; this
module adds the force schema's, the mixed dataset's, the env observation's and the loss feed's.
"""

from __future__ import annotations

# Dataset features and policy batch keys of the force schema (docs/data.md).
OBS_WRENCH = "observation.wrench"  # float32 (6,): fx fy fz tx ty tz
HAS_FORCE = "has_force"  # float32 (1,): 1 where the wrench was measured, 0 for the zero placeholder
INTERVENTION = "intervention"  # float32 (1,): 1 on human-correction frames
FORCE_KEYS: tuple[str, ...] = (OBS_WRENCH, HAS_FORCE, INTERVENTION)

WRENCH_NAMES: tuple[str, ...] = ("fx", "fy", "fz", "tx", "ty", "tz")
WRENCH_DIM = len(WRENCH_NAMES)
DEFAULT_WRENCH_FRAME = "end_effector"

# Per-sample source of a mixed-dataset item (never stored in a dataset).
SOURCE = "source"
SOURCE_OFFLINE = 0  # D_v
SOURCE_ONLINE = 1  # D_f

# Batch keys that must reach ``policy.forward`` through LeRobot's processor pipelines.
LIFT_BATCH_KEYS: tuple[str, ...] = (HAS_FORCE, SOURCE, INTERVENTION)

# An env observation, in LeRobot's gym layout (``lerobot.envs.utils.preprocess_observation``) plus the wrench.
ENV_PIXELS = "pixels"  # camera name -> (H, W, 3) uint8
ENV_AGENT_POS = "agent_pos"  # becomes observation.state
ENV_WRENCH = "wrench"  # becomes observation.wrench
ENV_WRENCH_STREAM = "wrench_stream"  # the control period's raw F/T samples
OBS_WRENCH_STREAM = "observation.wrench_stream"

# The env's step info. ``reason`` names why an episode ended (``success``, ``time_limit``, a task failure such as
# ``side_collision``); LeRobot keeps only floats from ``metrics`` (the last value of each per episode, written to
# ``eval_info.json``), so there the reason is one-hot: ``end_<reason>: 1.0``.
ENV_REASON = "reason"
ENV_SCORE = "score"  # the task's graded progress so far, in [0, 1] (docs/sim.md)
ENV_METRICS = "metrics"
END_REASON_PREFIX = "end_"

# Per-source training losses: in the policy's output dict and on the feed to the adaptive sampler.
LOSS_OFFLINE = "loss_offline"
LOSS_ONLINE = "loss_online"
SOURCE_LOSS_KEYS: tuple[str, ...] = (LOSS_OFFLINE, LOSS_ONLINE)
