"""`qgf record --robot-config FILE`: the same episode loop on a lerobot robot.

The file holds a lerobot `RobotConfig` (json or yaml, the same types `lerobot-record` uses), e.g.

    type: so101_follower
    port: /dev/ttyACM0
    id: my_arm
    cameras:
      body:  {type: opencv, index_or_path: 0, width: 640, height: 480, fps: 30}
      wrist: {type: opencv, index_or_path: 1, width: 640, height: 480, fps: 30}

The robot is made by lerobot's factory. Its motors become `observation.state` / `action` and its
cameras `observation.images.<name>` exactly as in `lerobot-record` (`hw_to_dataset_features`). The loop
runs at the dataset's fps in wall time; the clock starts with the first action; a timeout is decided
by the clock, and otherwise the operator is asked for the outcome at the end of each episode
(keys as in lerobot-record: Right arrow or `n` ends the episode early).
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from qgf_core.errors import QGFError
from qgf_core.rollouts.labels import check_outcome

OPERATOR_OUTCOMES = ("success", "failure")
Prompt = Callable[[str], str]  # shows a question, returns the operator's answer

# lerobot's robot and camera types register themselves when their modules are imported (as in lerobot-record).
_ROBOT_MODULES = (
    "lerobot.cameras.opencv", "lerobot.cameras.realsense", "lerobot.cameras.reachy2_camera", "lerobot.cameras.zmq",
    "lerobot.robots.so_follower", "lerobot.robots.koch_follower", "lerobot.robots.omx_follower",
    "lerobot.robots.bi_so_follower", "lerobot.robots.openarm_follower", "lerobot.robots.bi_openarm_follower",
    "lerobot.robots.rebot_b601_follower", "lerobot.robots.bi_rebot_b601_follower", "lerobot.robots.lekiwi",
    "lerobot.robots.hope_jr", "lerobot.robots.reachy2", "lerobot.robots.earthrover_mini_plus",
    "lerobot.robots.unitree_g1", "qgf_core.sim_robot",
)


def _register_robot_types() -> None:
    import importlib

    from lerobot.utils.import_utils import register_third_party_plugins

    for module in _ROBOT_MODULES:
        with contextlib.suppress(Exception):  # a robot whose optional SDK is missing is simply not offered
            importlib.import_module(module)
    with contextlib.suppress(Exception):
        register_third_party_plugins()


def load_robot_config(path: str | Path):
    """Parse a lerobot RobotConfig from a json / yaml file; one clear sentence when it is wrong."""
    import draccus
    from lerobot.robots.config import RobotConfig

    path = Path(path)
    if not path.is_file():
        raise QGFError(f"Robot config {path} does not exist; pass a json or yaml lerobot robot configuration.")
    if path.suffix.lower() not in (".json", ".yaml", ".yml"):
        raise QGFError(f"Robot config {path} must be a .json, .yaml or .yml file.")
    _register_robot_types()
    try:
        return draccus.parse(config_class=RobotConfig, config_path=str(path), args=[])
    except (Exception, SystemExit) as exc:  # draccus exits on parse errors
        known = ", ".join(sorted(RobotConfig.get_known_choices()))
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise QGFError(f"Robot config {path} is not a valid lerobot RobotConfig ({detail}); its `type` must be one of: {known}.") from None


def make_robot(config):
    from lerobot.robots import make_robot_from_config

    return make_robot_from_config(config)


def robot_features(robot, use_videos: bool) -> tuple[dict[str, dict], dict[str, tuple[int, int]], list[str], list[str]]:
    """lerobot-record's dataset features of this robot, plus its cameras (name -> (H, W)) and motor names."""
    from lerobot.utils.feature_utils import hw_to_dataset_features

    features = {
        **hw_to_dataset_features(robot.action_features, "action", use_videos),
        **hw_to_dataset_features(robot.observation_features, "observation", use_videos),
    }
    cameras = {
        key.removeprefix("observation.images."): tuple(spec["shape"][:2])
        for key, spec in features.items() if key.startswith("observation.images.")
    }
    if "observation.state" not in features or "action" not in features:
        raise QGFError(f"Robot {robot.name} reports no joint state or no joint action; qgf records arms with motors and cameras.")
    return features, cameras, list(features["observation.state"]["names"]), list(features["action"]["names"])


def ask_outcome(prompt: Prompt, episode_index: int) -> str:
    """Ask until the operator gives success / failure (s / f)."""
    shortcuts = {"s": "success", "f": "failure"}
    while True:
        answer = prompt(f"Episode {episode_index}: outcome? [s]uccess / [f]ailure").strip().lower()
        answer = shortcuts.get(answer, answer)
        if answer in OPERATOR_OUTCOMES:
            return check_outcome(answer)


class RobotEmbodiment:
    """A lerobot robot for the episode loop; outcomes come from the operator, timeouts from the clock."""

    source = "robot"
    label_source = "operator"

    def __init__(self, robot, state_names: list[str], action_names: list[str], cameras: list[str], *,
                 fps: int, prompt: Prompt, keyboard: bool = True,
                 stop: Callable[[int, float], bool] | None = None):
        self.robot = robot
        self.state_names = state_names
        self.action_names = action_names
        self.cameras = cameras
        self.fps = fps
        self.prompt = prompt
        self.stop = stop  # scripted operator: (episode index, s since first motion) -> end now
        self.episode_index = 0
        self._start = time.perf_counter()
        self._last_send: float | None = None
        self._listener, self._events = (None, {"exit_early": False})
        if keyboard:
            with contextlib.suppress(Exception):  # no display / no tty: episodes end by the clock or the policy
                from lerobot.utils.keyboard_input import init_keyboard_listener

                listener, events = init_keyboard_listener()
                self._listener, self._events = listener, events

    def _observation(self) -> dict[str, Any]:
        raw = self.robot.get_observation()
        obs = {f"observation.images.{cam}": np.ascontiguousarray(raw[cam]) for cam in self.cameras}
        obs["observation.state"] = np.array([raw[name] for name in self.state_names], dtype=np.float32)
        return obs

    def reset(self, seed: int) -> dict[str, Any]:
        reset_scene = getattr(self.robot, "reset_scene", None)
        if reset_scene is not None:  # the simulator stands in for the operator here
            reset_scene()
        else:
            self.prompt(f"Episode {self.episode_index}: reset the scene, then press Enter to start")
        self._events["exit_early"] = False
        self._start = time.perf_counter()
        self._last_send = None
        return self._observation()

    def step(self, action: np.ndarray, observe: bool = True) -> tuple[dict[str, Any] | None, str | None]:
        from lerobot.utils.robot_utils import precise_sleep

        if self._last_send is not None:  # at most fps actions per second; a slow chunk is not caught up in a burst
            precise_sleep(self._last_send + 1.0 / self.fps - time.perf_counter())
        self._last_send = time.perf_counter()
        self.robot.send_action({name: float(action[i]) for i, name in enumerate(self.action_names)})
        return (self._observation() if observe else None), None

    def clock(self) -> float:
        return time.perf_counter() - self._start

    def stop_requested(self, elapsed_s: float) -> bool:
        if self.stop is not None and self.stop(self.episode_index, elapsed_s):
            return True
        return bool(self._events.get("exit_early"))

    def final_outcome(self, outcome: str | None, steps: int) -> tuple[str, str]:
        return ask_outcome(self.prompt, self.episode_index), "operator"

    def close(self) -> None:
        if self._listener is not None:
            with contextlib.suppress(Exception):
                self._listener.stop()
        with contextlib.suppress(Exception):
            if self.robot.is_connected:
                self.robot.disconnect()
