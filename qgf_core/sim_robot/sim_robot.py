"""`SimRobot`: `BottleToBoxEnv` spoken to through lerobot's `Robot` interface (features, observation, action).

Motors are named like lerobot's arms (`joint1.pos` ... `joint7.pos`, `gripper.pos`), cameras are `body`
and `wrist`. A real robot's scene is reset by the operator; here `reset_scene()` stands in for that.
The simulator's own outcome is kept in `sim_outcome` for tests, while the recorder asks the operator.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot

from qgf_core.sim.configuration_sim import ACTION_NAMES, CAMERAS, STATE_NAMES
from qgf_core.sim_robot.config_sim_robot import SimRobotConfig


class SimRobot(Robot):
    config_class = SimRobotConfig
    name = "qgf_sim"

    def __init__(self, config: SimRobotConfig):
        super().__init__(config)
        self.config = config
        self._env = None
        self._obs: dict[str, Any] | None = None
        self._next_seed = int(config.seed)
        self.sim_outcome: str | None = None  # the simulator's verdict on the current episode

    @cached_property
    def observation_features(self) -> dict:
        size = self.config.image_size
        return {**{name: float for name in STATE_NAMES}, **{cam: (size, size, 3) for cam in CAMERAS}}

    @cached_property
    def action_features(self) -> dict:
        return {name: float for name in ACTION_NAMES}

    @property
    def is_connected(self) -> bool:
        return self._env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:  # a simulated arm needs no calibration
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        from qgf_core.sim.configuration_sim import SimConfig
        from qgf_core.sim.env import BottleToBoxEnv

        if self._env is not None:
            raise RuntimeError(f"{self} is already connected")
        self._env = BottleToBoxEnv(SimConfig(
            image_size=self.config.image_size, distractor=self.config.distractor, timeout_s=self.config.timeout_s,
        ))
        self.reset_scene()

    def reset_scene(self, seed: int | None = None) -> None:
        """What the operator does between episodes on a real robot: put the scene back (a new draw)."""
        if seed is None:
            seed, self._next_seed = self._next_seed, self._next_seed + 1
        self._obs, _ = self._env.reset(seed=int(seed))
        self.sim_outcome = None

    def get_observation(self) -> dict[str, Any]:
        if self._env is None:
            raise RuntimeError(f"{self} is not connected")
        state = self._obs["agent_pos"]
        obs: dict[str, Any] = {name: float(state[i]) for i, name in enumerate(STATE_NAMES)}
        obs.update({cam: self._obs["pixels"][cam] for cam in CAMERAS})
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if self._env is None:
            raise RuntimeError(f"{self} is not connected")
        vector = np.array([float(action[name]) for name in ACTION_NAMES], dtype=np.float32)
        self._obs, _, _, _, info = self._env.step(vector)
        if self.sim_outcome is None:
            self.sim_outcome = info["outcome"]
        return {name: float(vector[i]) for i, name in enumerate(ACTION_NAMES)}

    def disconnect(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None
