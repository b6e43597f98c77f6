"""LeRobot EnvConfig registration for the sim (placeholder until the sim lands)."""
