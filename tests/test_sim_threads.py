"""The simulator robot renders from whichever thread steps it (issue 16 item 9).

lerobot's async robot client builds and connects the robot in one thread and steps it from its
control thread; with EGL a context current in the first thread made every render in the second fail
with EGL_BAD_ACCESS after one action. Real pieces: SimRobot (a lerobot Robot), MuJoCo, the GL backend
this machine offers (EGL where it works).
"""

from __future__ import annotations

import os
import threading

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _actions(robot, n: int) -> list[dict]:
    start = robot.get_observation()
    names = list(robot.action_features)
    return [{name: float(start[name]) + 0.01 * (i + 1) * (k % 2) for k, name in enumerate(names)} for i in range(n)]


def _episode(step_in) -> list[dict]:
    """Connect in this thread, then 6 actions: 3 from `step_in`'s thread, 3 back in this one."""
    from qgf_core.sim_robot import SimRobot, SimRobotConfig

    robot = SimRobot(SimRobotConfig(image_size=32, seed=3))
    robot.connect()
    try:
        actions = _actions(robot, 6)
        frames: list[dict] = []
        errors: list[BaseException] = []

        def control_loop(chunk):
            try:
                for action in chunk:
                    robot.send_action(action)
                    frames.append({k: np.array(v) for k, v in robot.get_observation().items() if isinstance(v, np.ndarray)})
            except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
                errors.append(exc)

        step_in(lambda: control_loop(actions[:3]))
        assert not errors, errors
        control_loop(actions[3:])
        assert not errors, errors
        return frames
    finally:
        robot.disconnect()


def _in_a_thread(fn) -> None:
    t = threading.Thread(target=fn)
    t.start()
    t.join(timeout=120)


def test_sim_robot_steps_and_renders_from_a_control_thread():
    from qgf_core.sim.rendering import select_backend

    threaded = _episode(_in_a_thread)
    same_thread = _episode(lambda fn: fn())
    assert len(threaded) == len(same_thread) == 6
    for a, b in zip(threaded, same_thread):  # the other thread renders the very same pixels
        assert set(a) == {"body", "wrist"}
        for cam in a:
            assert a[cam].std() > 0
            np.testing.assert_array_equal(a[cam], b[cam])
    assert not np.array_equal(threaded[0]["body"], threaded[-1]["body"])  # the arm moved in the images
    assert select_backend() in ("egl", "osmesa")


def test_two_threads_take_turns_on_one_renderer():
    """Alternating threads (a receiver and a control loop both touching the robot) keep rendering."""
    from qgf_core.sim_robot import SimRobot, SimRobotConfig

    robot = SimRobot(SimRobotConfig(image_size=32, seed=1))
    robot.connect()
    errors: list[BaseException] = []
    try:
        actions = _actions(robot, 8)
        for i, action in enumerate(actions):
            def step(a=action):
                try:
                    robot.send_action(a)
                except BaseException as exc:  # noqa: BLE001
                    errors.append(exc)

            _in_a_thread(step) if i % 2 else step()
        assert not errors, errors
        assert robot.get_observation()["body"].std() > 0
    finally:
        robot.disconnect()
