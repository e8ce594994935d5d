"""Configuration of `SimRobot` (lerobot `RobotConfig` subclass, type "qgf_sim")."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.robots.config import RobotConfig


@RobotConfig.register_subclass("qgf_sim")
@dataclass
class SimRobotConfig(RobotConfig):
    """The bottle-to-box simulator behind lerobot's Robot interface (a robot config file: `type: qgf_sim`)."""

    image_size: int = 64  # height = width of both camera images (body, wrist) in pixels
    distractor: bool = False  # put the yellow tape measure into the scene
    seed: int = 0  # scene seed of the first episode; each later scene reset adds one
    timeout_s: float = 180.0  # the simulator's own time limit (the recorder's clock usually ends first)
    # The LeRobotDataset a stock lerobot script records from this robot (lerobot-rollout's --dataset.root):
    # when it saves an episode the robot labels it with the simulator's outcome (qgf_labels.json, as `qgf
    # record` does; "timeout" when the episode's clock ran out first) and starts the next episode on a new scene.
    dataset_root: str | None = None
