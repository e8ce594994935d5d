"""The simulator robot labels what a stock lerobot script records on it: each saved episode gets the
simulator's outcome in qgf_labels.json, and the next episode starts on a new scene.

Real pieces: SimRobot (a lerobot Robot), MuJoCo, a LeRobotDataset written with lerobot's own
`add_frame` / `save_episode` exactly as lerobot-rollout's episodic loop calls them, the scripted expert
driving the arm. `tests/test_lerobot_plugins.py` runs lerobot-rollout itself (slow).
"""

from __future__ import annotations

import numpy as np


def test_saved_episodes_get_the_simulators_outcome_and_a_new_scene(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    from qgf_core.rollouts.labels import read_labels
    from qgf_core.sim.configuration_sim import ACTION_NAMES
    from qgf_core.sim.expert import ScriptedExpert
    from qgf_core.sim_robot import SimRobot, SimRobotConfig

    root = tmp_path / "rollout"
    robot = SimRobot(SimRobotConfig(image_size=16, seed=7, dataset_root=str(root)))
    robot.connect()
    features = {**hw_to_dataset_features(robot.observation_features, "observation", use_video=False),
                **hw_to_dataset_features(robot.action_features, "action", use_video=False)}
    ds = LeRobotDataset.create("local/rollout", fps=15, root=root, features=features, robot_type="qgf_sim", use_videos=False)

    def episode(steps: int, expert: bool) -> tuple[np.ndarray, str | None]:
        first = None
        driver = None
        for i in range(steps):
            obs = robot.get_observation()
            if i == 0:
                first = obs["body"].copy()
                driver = ScriptedExpert(robot._env) if expert else None
            vector = driver.act() if driver else np.array([obs[n] for n in ACTION_NAMES], dtype=np.float32)  # hold still
            action = robot.send_action(dict(zip(ACTION_NAMES, vector.tolist())))
            ds.add_frame({**build_dataset_frame(features, obs, "observation"), **build_dataset_frame(features, action, "action"),
                          "task": "put the water bottle into the box"})
            if expert and robot.done:
                break
        outcome = robot.sim_outcome
        ds.save_episode()
        return first, outcome

    first0, outcome0 = episode(5, expert=False)  # the clock ends it undecided: a timeout, set by the clock
    assert outcome0 is None
    first1, outcome1 = episode(3000, expert=True)  # the scripted expert solves the next scene
    assert outcome1 == "success" and robot.reward == 1.0 and robot.done
    assert not np.array_equal(first0, first1), "episode 1 must start on a new scene"
    robot.disconnect()  # labels the episode saved last
    ds.finalize()

    labels = read_labels(root)
    assert {i: (label.outcome, label.source) for i, label in labels.items()} == {0: ("timeout", "clock"), 1: ("success", "simulator")}

    from typer.testing import CliRunner

    from qgf_cli.main import app

    listing = CliRunner().invoke(app, ["label", str(root), "--list"], env={"COLUMNS": "100"})
    assert listing.exit_code == 0, listing.output
    assert "success" in listing.output and "timeout" in listing.output
