"""Configuration of the built-in bottle-to-box simulator (one dataclass, every field one line)."""

from __future__ import annotations

from dataclasses import dataclass

from qgf_core.errors import QGFError

TASK = "put the water bottle into the box"
CAMERAS = ("body", "wrist")
# Joint and gripper names as lerobot's arms spell them: one spelling for the recorder, the simulator
# robot, the served client and the datasets.
STATE_NAMES = (*[f"joint{i}.pos" for i in range(1, 8)], "gripper.pos")  # gripper.pos: gripper-closed flag (0/1)
ACTION_NAMES = STATE_NAMES  # joint position targets, gripper.pos: command 0 open .. 1 closed
# Names accepted in `SimConfig.perturbations`; "distractor" is the same as `distractor=True`.
PERTURBATIONS = ("distractor", "lighting", "table_texture")


@dataclass
class SimConfig:
    """Scene, episode and rendering settings of `BottleToBoxEnv`."""

    image_size: int = 64  # height = width of each camera image in pixels (the shipped base policy sees 64x64)
    cameras: tuple[str, ...] = CAMERAS  # cameras rendered into obs["pixels"], any of "body" (third-person) and "wrist"
    fps: int = 15  # control steps per simulated second
    physics_substeps: int = 33  # mj_step calls per control step (timestep = 1 / (fps * substeps), about 2 ms)
    timeout_s: float = 180.0  # simulated seconds from the first step before the episode ends as "timeout"
    knocked_over_s: float | None = 2.0  # end as failure "bottle_knocked_over" once the bottle lies on its side on the table this long (None: never)
    distractor: bool = False  # place a yellow tape measure in the workspace, visible in the body camera
    perturbations: tuple[str, ...] = ()  # extra scene changes by name: "distractor", "lighting", "table_texture"
    bottle_xy: tuple[float, float] = (0.45, 0.15)  # nominal bottle position on the table (m, robot base frame)
    box_xy: tuple[float, float] = (0.45, -0.15)  # nominal centre of the box on the table (m)
    bottle_jitter_m: float = 0.04  # bottle x and y are drawn uniformly in nominal +- this (m)
    box_jitter_m: float = 0.04  # box x and y are drawn uniformly in nominal +- this (m)
    bottle_radius: float = 0.03  # radius of the bottle cylinder (m)
    bottle_height: float = 0.16  # height of the bottle (m)
    bottle_size_jitter: float = 0.0  # bottle radius and height are scaled by 1 +- this, drawn per episode
    bottle_mass_kg: float = 0.3  # mass of the (full) water bottle
    gripper_force_n: float = 20.0  # force limit of the gripper actuator (N)
    shadows: bool = False  # render shadows (several times slower on a CPU renderer; off keeps recording real-time)
    msaa_samples: int = 0  # multisample anti-aliasing samples per pixel (4 is smoother but renders ~2.5x slower on CPU)
    distractor_xy: tuple[float, float] = (0.30, 0.02)  # nominal position of the tape measure (m), jittered +-2 cm

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.perturbations = tuple(self.perturbations)
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise QGFError(f"SimConfig.cameras {self.cameras!r} must name one or more of {', '.join(CAMERAS)}.")
        bad = [p for p in self.perturbations if p not in PERTURBATIONS]
        if bad:
            raise QGFError(f"SimConfig.perturbations has unknown name(s) {bad}; use any of {', '.join(PERTURBATIONS)}.")
        if self.image_size < 8 or self.image_size > 1024:
            raise QGFError(f"SimConfig.image_size {self.image_size} must be between 8 and 1024 pixels.")
        if self.fps <= 0 or self.physics_substeps <= 0 or self.timeout_s <= 0:
            raise QGFError("SimConfig.fps, physics_substeps and timeout_s must all be positive.")

    @property
    def with_distractor(self) -> bool:
        """Whether the tape measure is in the scene (the flag or the perturbation name)."""
        return self.distractor or "distractor" in self.perturbations

    @property
    def max_steps(self) -> int:
        """Control steps before the timeout (2,700 at 15 Hz and 180 s)."""
        return int(round(self.timeout_s * self.fps))

    @property
    def control_dt(self) -> float:
        """Simulated seconds per control step."""
        return 1.0 / self.fps
