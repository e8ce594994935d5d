"""Recording sessions: LeRobotDatasets of rollouts, their session metadata and outcome labels."""
