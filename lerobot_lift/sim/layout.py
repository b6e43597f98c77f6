"""Layout of the env's actions and observations, shared by the env, the LeRobot config and the collector.

Kept free of MuJoCo imports so that registering the LeRobot env type stays cheap. The wrench's names are
:data:`lerobot_lift.keys.WRENCH_NAMES`, as in the datasets.
"""

ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper_opening")
ACTION_DIM = len(ACTION_NAMES)
STATE_DIM = len(STATE_NAMES)
CAMERAS = ("wrist", "front")
# Camera sizes (px, each side) the renderer can produce: its offscreen framebuffer is the largest.
MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 8, 640
OBS_TYPES = ("pixels_agent_pos", "state")
ROBOT_TYPE = "lift_sim"  # the datasets' robot_type
EMBODIMENTS = (
    "robot",
    "handheld",
)  # who records: the F/T robot, or the stage-one handheld device (no wrench)
