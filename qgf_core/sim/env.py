"""`BottleToBoxEnv`: the paper's bottle-to-box task as a gymnasium environment (lerobot conventions).

Observation: {"pixels": {"body": uint8 (H, W, 3), "wrist": uint8 (H, W, 3)}, "agent_pos": float32 (8,)}
with 7 joint angles (rad) and the gripper-closed flag (1 after a close command, 0 after an open one).
Action: float (8,) = 7 joint position targets (rad) + gripper command (0 open .. 1 closed), at `fps`.

An episode ends with one outcome: "success" (the bottle was released and rests inside the box,
upright or on its side), "failure" (the bottle fell off the table, or lies knocked over on the table
for `knocked_over_s`) or "timeout" (`timeout_s` of simulated time since the first step, reported as
truncation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from qgf_core.sim.configuration_sim import TASK, SimConfig
from qgf_core.sim.rendering import make_renderer, select_backend

select_backend()  # must run before mujoco is imported anywhere in this process

import mujoco  # noqa: E402

from qgf_core.sim.scene import (  # noqa: E402
    BOX_INNER_HALF_M,
    BOX_WALL_HEIGHT_M,
    FINGER_OPEN_M,
    HOME_QPOS,
    JOINTS,
    build_scene_xml,
)

OFF_TABLE_Z_M = -0.05  # bottle centre below the table top: it fell off
REST_SPEED_M_S = 0.05  # the bottle "rests" when its centre moves slower than this
DISTRACTOR_JITTER_M = 0.02  # placement variation of the tape measure


def _make_renderer(model, size: int):
    """A mujoco.Renderer, or one sentence saying how to get offscreen rendering to work."""
    import os

    try:
        return make_renderer(model, height=size, width=size)  # renders from whichever thread steps the env
    except Exception as exc:  # noqa: BLE001 - GL platform errors come in several types
        from qgf_core.errors import QGFError

        backend = os.environ.get("MUJOCO_GL", "unset")
        raise QGFError(
            f"Offscreen rendering failed (MUJOCO_GL={backend}: {exc}); install libegl1 libegl-mesa0 libgl1-mesa-dri "
            "libopengl0 (EGL) or libosmesa6 (OSMesa), import qgf_core.sim before mujoco, and check with `qgf doctor`."
        ) from exc


@dataclass
class Physics:
    """The compiled model and its state, for tests and the scripted expert."""

    model: Any  # mujoco.MjModel
    data: Any  # mujoco.MjData


class BottleToBoxEnv(gym.Env):
    """Put the water bottle into the box: a 7-joint arm with a parallel gripper and two cameras."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, config: SimConfig | None = None, render_mode: str | None = "rgb_array", **overrides: Any):
        self.config = config if config is not None else SimConfig(**overrides)
        if config is not None and overrides:
            raise TypeError("pass either a SimConfig or SimConfig fields as keyword arguments, not both")
        self.render_mode = render_mode
        self.task_description = TASK
        self.task = TASK
        self.metadata = dict(self.metadata, render_fps=self.config.fps)
        self._max_episode_steps = self.config.max_steps  # lerobot_eval reads this through env.call

        self.model = mujoco.MjModel.from_xml_string(build_scene_xml(self.config))
        self.data = mujoco.MjData(self.model)
        self.physics = Physics(self.model, self.data)
        self._ids()
        self._nominal = self._nominal_model_values()

        size = self.config.image_size
        joint_range = self.model.jnt_range[self._arm_joints].astype(np.float32)
        self.action_space = spaces.Box(
            low=np.append(joint_range[:, 0], 0.0).astype(np.float32),
            high=np.append(joint_range[:, 1], 1.0).astype(np.float32),
            dtype=np.float32,
        )
        image = spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({name: image for name in self.config.cameras}),
                # Joint ranges padded a little: constraint solving lets a joint sit just past its limit.
                "agent_pos": spaces.Box(
                    low=np.append(joint_range[:, 0] - 0.1, 0.0).astype(np.float32),
                    high=np.append(joint_range[:, 1] + 0.1, 1.0).astype(np.float32),
                    dtype=np.float32,
                ),
            }
        )
        self._renderer = None
        self._steps = 0
        self._knocked_over_steps = 0
        self._gripper_closed = False
        self._outcome: str | None = None
        self._failure_reason: str | None = None

    # ----- model bookkeeping -------------------------------------------------------------------
    def _ids(self) -> None:
        m = self.model
        name = mujoco.mj_name2id
        obj = mujoco.mjtObj
        self._arm_joints = np.array([name(m, obj.mjOBJ_JOINT, j) for j in JOINTS])
        self._arm_qpos = m.jnt_qposadr[self._arm_joints]
        self._arm_dof = m.jnt_dofadr[self._arm_joints]
        self._finger_joints = [name(m, obj.mjOBJ_JOINT, j) for j in ("finger_left", "finger_right")]
        self._finger_qpos = m.jnt_qposadr[self._finger_joints]
        self._bottle_body = name(m, obj.mjOBJ_BODY, "bottle")
        self._box_body = name(m, obj.mjOBJ_BODY, "box")
        self._tape_body = name(m, obj.mjOBJ_BODY, "tape_measure")  # -1 without the distractor
        free = name(m, obj.mjOBJ_JOINT, "bottle_free")
        self._bottle_qpos = m.jnt_qposadr[free]
        self._bottle_dof = m.jnt_dofadr[free]
        self._bottle_geoms = [name(m, obj.mjOBJ_GEOM, g) for g in ("bottle", "bottle_label", "bottle_cap")]
        self._finger_geoms = {name(m, obj.mjOBJ_GEOM, g) for g in ("finger_left", "finger_right")}
        self._grip_site = name(m, obj.mjOBJ_SITE, "grip")
        self._light = name(m, obj.mjOBJ_LIGHT, "top")
        self._table_mat = name(m, obj.mjOBJ_MATERIAL, "table_mat")

    def _nominal_model_values(self) -> dict[str, np.ndarray]:
        m = self.model
        return {
            "geom_size": m.geom_size[self._bottle_geoms].copy(),
            "geom_pos": m.geom_pos[self._bottle_geoms].copy(),
            "body_mass": float(m.body_mass[self._bottle_body]),
            "light_diffuse": m.light_diffuse[self._light].copy(),
            "light_dir": m.light_dir[self._light].copy(),
            "mat_rgba": m.mat_rgba[self._table_mat].copy(),
        }

    # ----- episode randomisation ---------------------------------------------------------------
    def _draw_scene(self, rng: np.random.Generator) -> dict[str, Any]:
        """All per-episode random values, always drawn in the same order (perturbations on or off)."""
        cfg = self.config
        for _ in range(100):  # keep the bottle clear of the box when a wide jitter is configured
            bottle_xy = np.asarray(cfg.bottle_xy) + rng.uniform(-1, 1, 2) * cfg.bottle_jitter_m
            box_xy = np.asarray(cfg.box_xy) + rng.uniform(-1, 1, 2) * cfg.box_jitter_m
            if np.max(np.abs(bottle_xy - box_xy)) > BOX_INNER_HALF_M + 0.01 + 2 * cfg.bottle_radius:
                break
        return {
            "bottle_xy": bottle_xy,
            "box_xy": box_xy,
            "bottle_yaw": rng.uniform(-np.pi, np.pi),
            "bottle_scale": 1.0 + rng.uniform(-1, 1) * cfg.bottle_size_jitter,
            "tape_xy": np.asarray(cfg.distractor_xy) + rng.uniform(-1, 1, 2) * DISTRACTOR_JITTER_M,
            "tape_yaw": rng.uniform(-np.pi, np.pi),
            "light_gain": rng.uniform(0.45, 1.35),
            "light_tilt": rng.uniform(-0.6, 0.6, 2),
            "table_tint": rng.uniform(0.6, 1.25, 3),
        }

    def _apply_scene(self, s: dict[str, Any]) -> None:
        m, d, cfg, nom = self.model, self.data, self.config, self._nominal
        # Bottle geoms were compiled at the largest size; scale them to this episode's size.
        scale = s["bottle_scale"] / (1.0 + cfg.bottle_size_jitter)
        m.geom_size[self._bottle_geoms] = nom["geom_size"] * scale
        m.geom_pos[self._bottle_geoms] = nom["geom_pos"] * scale
        r, hh = m.geom_size[self._bottle_geoms[0], :2]
        mass = nom["body_mass"]
        m.body_inertia[self._bottle_body] = [mass * (3 * r**2 + 4 * hh**2) / 12] * 2 + [mass * r**2 / 2]
        half_yaw = s["bottle_yaw"] / 2
        d.qpos[self._bottle_qpos : self._bottle_qpos + 7] = [*s["bottle_xy"], hh + 0.001, np.cos(half_yaw), 0, 0, np.sin(half_yaw)]
        m.body_pos[self._box_body, :2] = s["box_xy"]
        if self._tape_body >= 0:
            m.body_pos[self._tape_body, :2] = s["tape_xy"]
            m.body_quat[self._tape_body] = [np.cos(s["tape_yaw"] / 2), 0, 0, np.sin(s["tape_yaw"] / 2)]
        if "lighting" in cfg.perturbations:
            m.light_diffuse[self._light] = np.clip(nom["light_diffuse"] * s["light_gain"], 0, 1)
            direction = np.array([*s["light_tilt"], -1.0])
            m.light_dir[self._light] = direction / np.linalg.norm(direction)
        if "table_texture" in cfg.perturbations:
            m.mat_rgba[self._table_mat, :3] = np.clip(nom["mat_rgba"][:3] * s["table_tint"], 0, 1)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._arm_qpos] = HOME_QPOS
        d.qpos[self._finger_qpos] = FINGER_OPEN_M
        d.ctrl[:7] = HOME_QPOS
        d.ctrl[7] = FINGER_OPEN_M
        self.scene = self._draw_scene(self.np_random)
        self._apply_scene(self.scene)
        mujoco.mj_forward(m, d)
        self._steps = 0
        self._knocked_over_steps = 0
        self._gripper_closed = False
        self._outcome, self._failure_reason = None, None
        return self.observe(), self._info(is_success=False)

    # ----- stepping and outcomes ---------------------------------------------------------------
    def step(self, action):
        reward, terminated, truncated, info = self.advance(action)
        return self.observe(), reward, terminated, truncated, info

    def advance(self, action) -> tuple[float, bool, bool, dict[str, Any]]:
        """`step` without the observation: (reward, terminated, truncated, info).

        Rendering both cameras is most of a step's cost, and a chunk policy looks at the scene only when
        it decides; the recorder calls this between decisions and `observe()` at them. Physics and
        outcomes are the same either way (rendering only reads the state)."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (8,):
            raise ValueError(f"action must have 8 values (7 joint targets + gripper), got shape {action.shape}")
        action = np.clip(action, self.action_space.low, self.action_space.high)
        d = self.data
        d.ctrl[:7] = action[:7]
        d.ctrl[7] = FINGER_OPEN_M * (1.0 - action[7])
        self._gripper_closed = bool(action[7] >= 0.5)
        mujoco.mj_step(self.model, d, nstep=self.config.physics_substeps)
        self._steps += 1

        success = False
        if self._outcome is None:
            self._knocked_over_steps = self._knocked_over_steps + 1 if self.bottle_knocked_over() else 0
            knocked_over_s = self.config.knocked_over_s
            if self.bottle_position()[2] < OFF_TABLE_Z_M:
                self._outcome, self._failure_reason = "failure", "bottle_off_table"
            elif knocked_over_s is not None and self._knocked_over_steps >= max(1, round(knocked_over_s * self.config.fps)):
                self._outcome, self._failure_reason = "failure", "bottle_knocked_over"
            elif self.bottle_in_box() and self.bottle_released() and self.bottle_resting():
                self._outcome, success = "success", True
            elif self._steps >= self.config.max_steps:
                self._outcome, self._failure_reason = "timeout", "timeout"
        terminated = self._outcome in ("success", "failure")
        truncated = self._outcome == "timeout"
        return (1.0 if success else 0.0), terminated, truncated, self._info(is_success=success)

    def bottle_in_box(self) -> bool:
        """The bottle's centre is over the box's inner footprint and its lowest point is down in the box
        (upright, on its side or leaning; not lying across the rim)."""
        offset = self.bottle_position() - self.data.xpos[self._box_body]
        r, hh = self.model.geom_size[self._bottle_geoms[0], :2]
        axis_z = abs(self.data.xmat[self._bottle_body][8])  # z component of the bottle's axis
        lowest = offset[2] - axis_z * hh - np.sqrt(max(0.0, 1.0 - axis_z**2)) * r
        return bool(np.all(np.abs(offset[:2]) < BOX_INNER_HALF_M) and -0.01 < lowest < BOX_WALL_HEIGHT_M - 0.03)

    def bottle_knocked_over(self) -> bool:
        """The bottle lies on its side on the table outside the box, untouched and at rest (only then:
        a bottle carried sideways is not knocked over)."""
        axis_z = abs(self.data.xmat[self._bottle_body][8])
        r, _ = self.bottle_size()
        on_table = self.bottle_position()[2] < r + 0.015
        return bool(axis_z < 0.5 and on_table and not self.bottle_in_box() and self.bottle_resting() and not self.bottle_touches_fingers())

    def bottle_released(self) -> bool:
        """The gripper was commanded open and no finger touches the bottle."""
        return not self._gripper_closed and not self.bottle_touches_fingers()

    def bottle_touches_fingers(self) -> bool:
        d = self.data
        bottle = self._bottle_geoms[0]
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            if (g1 == bottle and g2 in self._finger_geoms) or (g2 == bottle and g1 in self._finger_geoms):
                return True
        return False

    def bottle_resting(self) -> bool:
        return bool(np.linalg.norm(self.data.qvel[self._bottle_dof : self._bottle_dof + 3]) < REST_SPEED_M_S)

    # ----- observations ------------------------------------------------------------------------
    def agent_pos(self) -> np.ndarray:
        q = self.data.qpos[self._arm_qpos]
        return np.append(q, float(self._gripper_closed)).astype(np.float32)

    def render_cameras(self) -> dict[str, np.ndarray]:
        """One uint8 (H, W, 3) image per configured camera."""
        if self._renderer is None:
            size = self.config.image_size
            self._renderer = _make_renderer(self.model, size)
            flags = self._renderer.scene.flags
            flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.config.shadows)
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        images = {}
        for camera in self.config.cameras:
            self._renderer.update_scene(self.data, camera=camera)
            images[camera] = self._renderer.render()
        return images

    def observe(self) -> dict[str, Any]:
        """The observation of the current state: both camera images and the joint state."""
        return {"pixels": self.render_cameras(), "agent_pos": self.agent_pos()}

    def _info(self, is_success: bool) -> dict[str, Any]:
        return {
            "is_success": bool(is_success),
            "outcome": self._outcome,
            "failure_reason": self._failure_reason,
            "elapsed_s": self._steps / self.config.fps,
            "steps": self._steps,
        }

    def render(self):
        """The body camera image (gym's rgb_array render mode)."""
        size = self.config.image_size
        if self._renderer is None or "body" not in self.config.cameras:
            renderer = _make_renderer(self.model, size)
            renderer.update_scene(self.data, camera="body")
            image = renderer.render()
            renderer.close()
            return image
        self._renderer.update_scene(self.data, camera="body")
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ----- direct state access (tests, the scripted expert) ------------------------------------
    @property
    def outcome(self) -> str | None:
        return self._outcome

    @property
    def steps(self) -> int:
        return self._steps

    def bottle_position(self) -> np.ndarray:
        return self.data.xpos[self._bottle_body].copy()

    def bottle_quat(self) -> np.ndarray:
        return self.data.xquat[self._bottle_body].copy()

    def bottle_size(self) -> tuple[float, float]:
        """(radius, height) of this episode's bottle."""
        r, hh = self.model.geom_size[self._bottle_geoms[0], :2]
        return float(r), float(2 * hh)

    def box_position(self) -> np.ndarray:
        return self.data.xpos[self._box_body].copy()

    def grip_position(self) -> np.ndarray:
        return self.data.site_xpos[self._grip_site].copy()

    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self._arm_qpos].copy()

    def set_bottle_pose(self, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Teleport the bottle (at rest) and recompute the derived state."""
        a = self._bottle_qpos
        self.data.qpos[a : a + 3] = pos
        self.data.qpos[a + 3 : a + 7] = np.asarray(quat) / np.linalg.norm(quat)
        self.data.qvel[self._bottle_dof : self._bottle_dof + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def set_joint_positions(self, q, gripper_closed: bool = False) -> None:
        """Teleport the arm (targets included) and recompute the derived state."""
        self.data.qpos[self._arm_qpos] = q
        self.data.qvel[self._arm_dof] = 0.0
        self.data.ctrl[:7] = q
        self.data.ctrl[7] = 0.0 if gripper_closed else FINGER_OPEN_M
        self._gripper_closed = gripper_closed
        mujoco.mj_forward(self.model, self.data)

    # ----- exact save / restore (`qgf probe`) ---------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """A picklable snapshot of the episode in progress, for `set_state` on this env or another one
        built with the same SimConfig.

        "physics" is mj_getState with mjSTATE_INTEGRATION (time, qpos, qvel, act, warm start, ctrl,
        applied forces, mocap, ...): everything the future of the episode depends on. "data" is a full
        copy of MjData besides it, because after mj_step the derived quantities (body poses, contacts)
        still describe the last substep's start; restoring them too makes the restored observation
        render bit-for-bit as the original one. "scene" is the episode's drawn scene (it changed model
        values: bottle size, box position, light), the rest is this env's episode bookkeeping.
        """
        import copy

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(self.model, spec), dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, physics, spec)
        return {
            "physics": physics,
            "data": copy.copy(self.data),
            "scene": copy.deepcopy(self.scene),
            "steps": self._steps,
            "knocked_over_steps": self._knocked_over_steps,
            "gripper_closed": self._gripper_closed,
            "outcome": self._outcome,
            "failure_reason": self._failure_reason,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from a `get_state` snapshot: stepping from here repeats the original episode exactly."""
        import copy

        self.scene = copy.deepcopy(state["scene"])
        self._apply_scene(self.scene)
        mujoco.mj_setState(self.model, self.data, np.asarray(state["physics"], dtype=np.float64), mujoco.mjtState.mjSTATE_INTEGRATION)
        if state.get("data") is not None:
            mujoco.mj_copyData(self.data, self.model, state["data"])  # derived quantities as the original left them
        else:
            mujoco.mj_forward(self.model, self.data)
        self._steps = int(state["steps"])
        self._knocked_over_steps = int(state["knocked_over_steps"])
        self._gripper_closed = bool(state["gripper_closed"])
        self._outcome, self._failure_reason = state["outcome"], state["failure_reason"]

    def __del__(self):  # renderers hold GL contexts; free them even when close() was forgotten
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
