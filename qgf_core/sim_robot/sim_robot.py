"""`SimRobot`: `BottleToBoxEnv` spoken to through lerobot's `Robot` interface (features, observation, action).

Motors are named like lerobot's arms (`joint1.pos` ... `joint7.pos`, `gripper.pos`), cameras are `body`
and `wrist`. A real robot's scene is reset by the operator; here `reset_scene()` stands in for that.
The simulator's own outcome is kept in `sim_outcome` (with `reward` and `done`), while `qgf record
--robot-config` asks the operator, as it would on a real robot.

Stock lerobot scripts (`lerobot-rollout`) record frames only: a robot's observation may hold joints and
cameras, nothing else reaches the dataset. With `dataset_root` set to the dataset being recorded, the robot
watches its `meta/info.json`: when an episode is saved it labels that episode with the simulator's outcome
(`qgf_labels.json`, source "simulator"; "timeout" from the clock when the episode ended undecided) and puts
a new scene in front of the policy for the next one, so `qgf label DATASET --list`, `qgf align` and `qgf
report` read the outcomes as they read `qgf record`'s.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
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
        self.reward = 0.0  # the episode's reward so far: 1.0 once it succeeded
        self.done = False  # the episode has an outcome (success, failure or the simulator's timeout)
        self._saved_episodes = 0  # episodes of `config.dataset_root` already labelled
        self._info_mtime: int | None = None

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
        if self.config.dataset_root is not None:
            self._saved_episodes = self._dataset_episodes() or 0  # a resumed dataset: its episodes were labelled then

    def reset_scene(self, seed: int | None = None) -> None:
        """What the operator does between episodes on a real robot: put the scene back (a new draw)."""
        if seed is None:
            seed, self._next_seed = self._next_seed, self._next_seed + 1
        self._obs, _ = self._env.reset(seed=int(seed))
        self.sim_outcome, self.reward, self.done = None, 0.0, False

    def _dataset_episodes(self) -> int | None:
        """`total_episodes` of the dataset at `config.dataset_root` (None before its first save)."""
        info = Path(self.config.dataset_root) / "meta" / "info.json"
        try:
            mtime = info.stat().st_mtime_ns
            if mtime == self._info_mtime:
                return self._saved_episodes
            total = int(json.loads(info.read_text())["total_episodes"])
        except (OSError, ValueError, KeyError, TypeError):
            return None
        self._info_mtime = mtime
        return total

    def _label_saved_episodes(self) -> bool:
        """Label the episodes the dataset saved since the last call; True when there were any."""
        total = self._dataset_episodes() if self.config.dataset_root is not None else None
        if total is None or total <= self._saved_episodes:
            return False
        from qgf_core.rollouts.labels import set_label

        outcome = self.sim_outcome or "timeout"
        for index in range(self._saved_episodes, total):  # one at a time in practice
            set_label(Path(self.config.dataset_root), index, outcome, "simulator" if self.sim_outcome else "clock")
        self._saved_episodes = total
        return True

    def get_observation(self) -> dict[str, Any]:
        if self._env is None:
            raise RuntimeError(f"{self} is not connected")
        if self._label_saved_episodes():  # the last episode was saved: the next one starts on a new scene
            self.reset_scene()
        state = self._obs["agent_pos"]
        obs: dict[str, Any] = {name: float(state[i]) for i, name in enumerate(STATE_NAMES)}
        obs.update({cam: self._obs["pixels"][cam] for cam in CAMERAS})
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if self._env is None:
            raise RuntimeError(f"{self} is not connected")
        vector = np.array([float(action[name]) for name in ACTION_NAMES], dtype=np.float32)
        self._obs, reward, terminated, truncated, info = self._env.step(vector)
        if self.sim_outcome is None:
            self.sim_outcome, self.reward, self.done = info["outcome"], float(reward), bool(terminated or truncated)
        return {name: float(vector[i]) for i, name in enumerate(ACTION_NAMES)}

    def disconnect(self) -> None:
        if self._env is not None:
            self._label_saved_episodes()  # the last episode is saved before the robot is disconnected
            self._env.close()
            self._env = None
