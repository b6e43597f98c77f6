import lerobot_lift  # noqa: F401  # LeRobot's plugin discovery imports this module by distribution name.
