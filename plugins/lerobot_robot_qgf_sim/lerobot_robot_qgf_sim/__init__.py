"""lerobot plugin: `--robot.type=qgf_sim`, the qgf simulator behind lerobot's `Robot` interface.

lerobot's scripts (`lerobot-record`, `lerobot-rollout`, `python -m lerobot.async_inference.robot_client`)
call `register_third_party_plugins()`, which imports every installed distribution named
`lerobot_robot_*`; importing this one registers `SimRobotConfig` under "qgf_sim". Everything lives in
`qgf_core.sim_robot`, where `make_robot_from_config` finds `SimRobot` beside its config.
"""

from qgf_core.sim_robot import SimRobot, SimRobotConfig

__all__ = ["SimRobot", "SimRobotConfig"]
