"""`ScriptedExpert`: Cartesian waypoints for the grip site turned into joint targets by damped least
squares IK on mujoco's site Jacobian (`mj_jacSite`).

Waypoints: straight up to a safe height, above the bottle, down around it, close, lift, over the box, lower, open, back up. Each
control step moves a Cartesian target a bounded distance toward the current waypoint and solves for
joint targets on a kinematic copy of the arm (the commanded posture, not the lagging measured one),
so the actions are smooth joint position targets of the env's own 8-d action space. The gripper
axis is held pointing down with its yaw left free (a cylinder does not care), and a null-space pull
toward the home posture keeps the redundant joint away from its limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qgf_core.sim.env import BottleToBoxEnv, mujoco
from qgf_core.sim.scene import HOME_QPOS


@dataclass
class ExpertConfig:
    """Speeds, heights and gains of the scripted expert."""

    speed_m_s: float = 0.15  # Cartesian speed of the grip target between waypoints
    descend_speed_m_s: float = 0.08  # slower speed on the way down around the bottle and into the box
    approach_height_m: float = 0.10  # height above the grasp point where the descent starts
    grasp_below_top_m: float = 0.05  # grip site this far below the bottle top (fingers cover the upper part)
    carry_height_m: float = 0.30  # grip site height while carrying (bottle bottom clears the box rim)
    drop_height_m: float = 0.02  # bottle bottom this far above the box floor when the gripper opens
    close_steps: int = 8  # control steps holding still while the gripper closes or opens
    reach_tolerance_m: float = 0.012  # measured grip site this close to the waypoint counts as reached
    damping: float = 0.05  # damped least squares lambda
    orientation_weight: float = 0.5  # weight of the gripper-points-down error against the position error (m per rad)
    posture_gain: float = 0.05  # null-space pull toward the home posture per IK iteration
    ik_iterations: int = 3  # IK iterations per control step
    max_joint_step_rad: float = 0.15  # largest joint target change per control step


class ScriptedExpert:
    """Reads the env's true state and returns 8-d actions (7 joint targets + gripper command)."""

    PHASES = ("rise", "approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")

    def __init__(self, env: BottleToBoxEnv, config: ExpertConfig | None = None):
        self.env = env
        self.config = config or ExpertConfig()
        model = env.model
        self._kin = mujoco.MjData(model)  # kinematic copy for IK; never stepped
        self._dofs = env._arm_dof
        self._qpos_adr = env._arm_qpos
        self._site = env._grip_site
        self._lo, self._hi = model.jnt_range[env._arm_joints].T
        self._home = np.asarray(HOME_QPOS)
        self.reset()

    def reset(self) -> None:
        """Start a new episode from the env's current (just reset) state."""
        self.phase = "rise"
        self.q_cmd = self.env.joint_positions()
        self.target = self._site_position(self.q_cmd)
        self._start = self.target.copy()
        self.gripper = 0.0
        self._phase_steps = 0
        self._grasp_xy = None

    # ----- kinematics ---------------------------------------------------------------------------
    def _forward(self, q: np.ndarray) -> None:
        self._kin.qpos[self._qpos_adr] = q
        mujoco.mj_kinematics(self.env.model, self._kin)
        mujoco.mj_comPos(self.env.model, self._kin)

    def _site_position(self, q: np.ndarray) -> np.ndarray:
        self._forward(q)
        return self._kin.site_xpos[self._site].copy()

    def _ik_step(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        """One damped least squares step toward `target` with the gripper axis pointing down."""
        c = self.config
        self._forward(q)
        position = self._kin.site_xpos[self._site]
        axis = self._kin.site_xmat[self._site].reshape(3, 3)[:, 2]
        jacp = np.zeros((3, self.env.model.nv))
        jacr = np.zeros((3, self.env.model.nv))
        mujoco.mj_jacSite(self.env.model, self._kin, jacp, jacr, self._site)
        # Rotations about the gripper axis itself (yaw) are left free: project them out.
        free_yaw = np.eye(3) - np.outer(axis, axis)
        jac = np.vstack([jacp[:, self._dofs], c.orientation_weight * free_yaw @ jacr[:, self._dofs]])
        error = np.concatenate([target - position, c.orientation_weight * np.cross(axis, [0.0, 0.0, -1.0])])
        jjt = jac @ jac.T + c.damping**2 * np.eye(6)
        dq = jac.T @ np.linalg.solve(jjt, error)
        null = np.eye(7) - np.linalg.pinv(jac) @ jac
        dq += null @ (c.posture_gain * (self._home - q))
        return q + dq

    # ----- the script ---------------------------------------------------------------------------
    def _waypoint(self) -> tuple[np.ndarray, float, float]:
        """(grip site waypoint, speed, gripper command) of the current phase."""
        c, env = self.config, self.env
        bottle = env.bottle_position()
        _, height = env.bottle_size()
        grasp_z = height - c.grasp_below_top_m  # the bottle stands on the table top (z = 0)
        box = env.box_position()
        release_z = 0.01 + c.drop_height_m + grasp_z  # box floor is 1 cm thick
        xy = bottle[:2] if self._grasp_xy is None else self._grasp_xy
        return {
            # Straight up first: moving sideways at the start height could sweep the fingers into a
            # bottle placed close to the robot.
            "rise": (np.r_[self._start[:2], max(self._start[2], grasp_z + c.approach_height_m)], c.speed_m_s, 0.0),
            "approach": (np.r_[bottle[:2], grasp_z + c.approach_height_m], c.speed_m_s, 0.0),
            "descend": (np.r_[bottle[:2], grasp_z], c.descend_speed_m_s, 0.0),
            "close": (self.target, c.speed_m_s, 1.0),
            "lift": (np.r_[xy, c.carry_height_m], c.speed_m_s, 1.0),
            "carry": (np.r_[box[:2], c.carry_height_m], c.speed_m_s, 1.0),
            "lower": (np.r_[box[:2], release_z], c.descend_speed_m_s, 1.0),
            "release": (self.target, c.speed_m_s, 0.0),
            "retreat": (np.r_[box[:2], c.carry_height_m], c.speed_m_s, 0.0),
        }[self.phase]

    def _advance(self, waypoint: np.ndarray) -> None:
        c, env = self.config, self.env
        reached = np.linalg.norm(self.target - waypoint) < 1e-4 and (
            np.linalg.norm(env.grip_position() - waypoint) < c.reach_tolerance_m
        )
        holding = self.phase in ("close", "release")
        if holding and self._phase_steps < c.close_steps:
            return
        if not holding and not reached:
            return
        if self.phase == "descend":
            self._grasp_xy = self.target[:2].copy()
        if self.phase == "lift" and not self._bottle_in_hand():
            self.phase, self._grasp_xy = "approach", None  # the grasp slipped: go back for it
            self.gripper = 0.0
        elif self.phase != "retreat":
            self.phase = self.PHASES[self.PHASES.index(self.phase) + 1]
        self._phase_steps = 0

    def _bottle_in_hand(self) -> bool:
        offset = self.env.bottle_position() - self.env.grip_position()
        return bool(np.linalg.norm(offset[:2]) < 0.03 and self.env.bottle_position()[2] > 0.1)

    def act(self, obs=None) -> np.ndarray:
        """The next action (7 joint targets, gripper command) for the env's current state."""
        c = self.config
        waypoint, speed, gripper = self._waypoint()
        self._advance(waypoint)
        waypoint, speed, gripper = self._waypoint()
        self._phase_steps += 1
        step = speed / self.env.config.fps
        delta = waypoint - self.target
        distance = np.linalg.norm(delta)
        self.target = waypoint.copy() if distance <= step else self.target + delta / distance * step
        q = self.q_cmd
        for _ in range(c.ik_iterations):
            q = self._ik_step(q, self.target)
        q = self.q_cmd + np.clip(q - self.q_cmd, -c.max_joint_step_rad, c.max_joint_step_rad)
        self.q_cmd = np.clip(q, self._lo, self._hi)
        self.gripper = gripper
        return np.append(self.q_cmd, gripper).astype(np.float32)


def run_expert_episode(env: BottleToBoxEnv, seed: int, expert: ScriptedExpert | None = None) -> dict:
    """One seeded episode of the scripted expert until its outcome: {"seed", "outcome", "steps", ...}."""
    import time

    expert = expert or ScriptedExpert(env)
    obs, info = env.reset(seed=seed)
    expert.reset()
    start = time.perf_counter()
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    return {
        "seed": seed,
        "outcome": info["outcome"],
        "failure_reason": info["failure_reason"],
        "steps": info["steps"],
        "wall_s": time.perf_counter() - start,
    }
