"""The built-in simulator as a lerobot `Robot` (type "qgf_sim"), so the real-robot path can be exercised.

`SimRobotConfig` is registered with lerobot's `RobotConfig` registry; lerobot's own factory
(`make_robot_from_config`) finds `SimRobot` in this package by its name. The installed plugin
distribution `lerobot_robot_qgf_sim` (plugins/) imports this package, so lerobot's scripts accept
`--robot.type=qgf_sim` as they are. Importing it imports lerobot (the robot base classes), so only the
commands that need it import it.
"""

from qgf_core.sim_robot.config_sim_robot import SimRobotConfig
from qgf_core.sim_robot.sim_robot import SimRobot

__all__ = ["SimRobot", "SimRobotConfig"]
