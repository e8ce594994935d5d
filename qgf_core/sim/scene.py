"""The bottle-to-box scene as an MJCF string, written for this project.

A 7-revolute-joint arm built from capsules (about 0.7 m reach from the shoulder) with a two-finger
parallel gripper, a water bottle (cylinder on a free joint) standing beside an open box on a table, a
camera mounted on the robot's body looking at the workspace and a camera on the wrist.

Only the structure depends on the config (distractor present, table texture, image size); everything
an episode varies (bottle and box placement, bottle size, lighting, table tint) is set on the compiled
model at reset, so one compiled model and one renderer serve a whole session.
"""

from __future__ import annotations

from qgf_core.sim.configuration_sim import SimConfig

JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7")
# A ready posture with the gripper pointing down above the workspace (pitches sum to pi).
HOME_QPOS = (0.0, 0.25, 0.0, 1.95, 0.0, 0.9416, 0.0)
FINGER_OPEN_M = 0.045  # opening of each finger from the centre line when the gripper is open
BOX_INNER_HALF_M = 0.08  # half the inner width of the (square) box
BOX_WALL_HEIGHT_M = 0.10  # height of the box walls above the table (floor included)
TABLE_HALF = (0.45, 0.45)  # table top half extents in x and y around TABLE_CENTER_XY
TABLE_CENTER_XY = (0.35, 0.0)

# Collision groups: arm geoms (contype 2, conaffinity 1) never collide with each other, only with the
# world, the bottle and the box (contype 1, conaffinity 3): no self-collision to tune.
_ARM = 'contype="2" conaffinity="1"'
_WORLD = 'contype="1" conaffinity="3"'
_VISUAL = 'contype="0" conaffinity="0" mass="0"'


def _table_material(config: SimConfig) -> tuple[str, str]:
    if "table_texture" in config.perturbations:
        asset = (
            '<texture name="table_tex" type="2d" builtin="checker" width="64" height="64" '
            'rgb1="0.62 0.50 0.36" rgb2="0.45 0.34 0.22" mark="edge" markrgb="0.3 0.22 0.15"/>'
            '<material name="table_mat" texture="table_tex" texrepeat="6 6" rgba="1 1 1 1"/>'
        )
    else:
        asset = '<material name="table_mat" rgba="0.55 0.45 0.33 1"/>'
    return asset, 'material="table_mat"'


def _bottle(config: SimConfig) -> str:
    # Compiled at the largest size an episode can draw, so collision bounds stay conservative when the
    # env shrinks the geoms at reset.
    scale = 1.0 + config.bottle_size_jitter
    r, hh = config.bottle_radius * scale, config.bottle_height / 2 * scale
    x, y = config.bottle_xy
    return f"""
    <body name="bottle" pos="{x} {y} {hh + 0.001}">
      <freejoint name="bottle_free"/>
      <geom name="bottle" type="cylinder" size="{r} {hh}" mass="{config.bottle_mass_kg}" rgba="0.35 0.65 0.95 1"
            friction="1.5 0.02 0.001" condim="4" {_WORLD}/>
      <geom name="bottle_label" type="cylinder" size="{r * 1.02} {hh * 0.25}" pos="0 0 {-hh * 0.15}"
            rgba="0.95 0.95 0.95 1" {_VISUAL}/>
      <geom name="bottle_cap" type="cylinder" size="{r * 0.45} {hh * 0.08}" pos="0 0 {hh * 1.05}"
            rgba="0.1 0.3 0.8 1" {_VISUAL}/>
    </body>"""


def _box(config: SimConfig) -> str:
    x, y = config.box_xy
    a, t, h = BOX_INNER_HALF_M, 0.005, BOX_WALL_HEIGHT_M / 2
    colour = 'rgba="0.72 0.55 0.35 1"'
    return f"""
    <body name="box" pos="{x} {y} 0">
      <geom name="box_floor" type="box" size="{a + 2 * t} {a + 2 * t} {t}" pos="0 0 {t}" {colour} {_WORLD}/>
      <geom name="box_wall_px" type="box" size="{t} {a + 2 * t} {h}" pos="{a + t} 0 {h}" {colour} {_WORLD}/>
      <geom name="box_wall_nx" type="box" size="{t} {a + 2 * t} {h}" pos="{-a - t} 0 {h}" {colour} {_WORLD}/>
      <geom name="box_wall_py" type="box" size="{a} {t} {h}" pos="0 {a + t} {h}" {colour} {_WORLD}/>
      <geom name="box_wall_ny" type="box" size="{a} {t} {h}" pos="0 {-a - t} {h}" {colour} {_WORLD}/>
    </body>"""


def _distractor(config: SimConfig) -> str:
    if not config.with_distractor:
        return ""
    x, y = config.distractor_xy
    # A yellow tape measure lying flat: the case, its black belt clip and the silver tape end.
    return f"""
    <body name="tape_measure" pos="{x} {y} 0" euler="0 0 0.5">
      <geom name="tape_case" type="box" size="0.035 0.035 0.02" pos="0 0 0.02" rgba="1.0 0.82 0.05 1" {_WORLD}/>
      <geom name="tape_clip" type="box" size="0.02 0.036 0.008" pos="-0.01 0 0.02" rgba="0.08 0.08 0.08 1" {_VISUAL}/>
      <geom name="tape_end" type="box" size="0.006 0.012 0.003" pos="0.041 0 0.004" rgba="0.75 0.75 0.7 1" {_VISUAL}/>
    </body>"""


def _arm() -> str:
    def joint(name: str, axis: str, lo: float, hi: float) -> str:
        return f'<joint name="{name}" axis="{axis}" range="{lo} {hi}"/>'

    return f"""
    <body name="base" pos="0 0 0">
      <geom name="pedestal" type="cylinder" size="0.07 0.05" pos="0 0 0.05" rgba="0.25 0.25 0.28 1" {_WORLD}/>
      <camera name="body" mode="targetbody" target="workspace" pos="-0.05 0.6 0.85" fovy="55"/>
      <body name="link1" pos="0 0 0.1" gravcomp="1">
        {joint("joint1", "0 0 1", -2.9, 2.9)}
        <geom type="capsule" fromto="0 0 0 0 0 0.1" size="0.05" rgba="0.9 0.9 0.92 1" {_ARM}/>
        <body name="link2" pos="0 0 0.1" gravcomp="1">
          {joint("joint2", "0 1 0", -1.8, 1.8)}
          <geom type="capsule" fromto="0 0 0 0 0 0.16" size="0.045" rgba="0.9 0.9 0.92 1" {_ARM}/>
          <body name="link3" pos="0 0 0.16" gravcomp="1">
            {joint("joint3", "0 0 1", -2.9, 2.9)}
            <geom type="capsule" fromto="0 0 0 0 0 0.16" size="0.04" rgba="0.3 0.3 0.35 1" {_ARM}/>
            <body name="link4" pos="0 0 0.16" gravcomp="1">
              {joint("joint4", "0 1 0", -0.2, 2.8)}
              <geom type="capsule" fromto="0 0 0 0 0 0.15" size="0.035" rgba="0.9 0.9 0.92 1" {_ARM}/>
              <body name="link5" pos="0 0 0.15" gravcomp="1">
                {joint("joint5", "0 0 1", -2.9, 2.9)}
                <geom type="capsule" fromto="0 0 0 0 0 0.15" size="0.032" rgba="0.3 0.3 0.35 1" {_ARM}/>
                <body name="link6" pos="0 0 0.15" gravcomp="1">
                  {joint("joint6", "0 1 0", -2.0, 2.0)}
                  <geom type="capsule" fromto="0 0 0 0 0 0.05" size="0.03" rgba="0.9 0.9 0.92 1" {_ARM}/>
                  <body name="link7" pos="0 0 0.06" gravcomp="1">
                    {joint("joint7", "0 0 1", -2.9, 2.9)}
                    <geom name="palm" type="box" size="0.025 0.06 0.015" pos="0 0 0.03" rgba="0.2 0.2 0.22 1" {_ARM}/>
                    <camera name="wrist" pos="-0.07 0 0.02" xyaxes="0 1 0 0.94 0 -0.34" fovy="75"/>
                    <site name="grip" pos="0 0 0.095" size="0.005" rgba="1 0 0 0" group="5"/>
                    <body name="finger_left" pos="0 0 0.045" gravcomp="1">
                      <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN_M + 0.005}"/>
                      <geom name="finger_left" type="box" size="0.012 0.006 0.04" pos="0 0.006 0.04"
                            rgba="0.15 0.15 0.15 1" friction="1.5 0.02 0.001" condim="4" {_ARM}/>
                    </body>
                    <body name="finger_right" pos="0 0 0.045" gravcomp="1">
                      <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN_M + 0.005}"/>
                      <geom name="finger_right" type="box" size="0.012 0.006 0.04" pos="0 -0.006 0.04"
                            rgba="0.15 0.15 0.15 1" friction="1.5 0.02 0.001" condim="4" {_ARM}/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _actuators(config: SimConfig) -> str:
    gains = (600, 600, 300, 300, 120, 120, 60)  # shoulder joints carry the most inertia
    lines = []
    for name, kp in zip(JOINTS, gains):
        lines.append(f'<position name="{name}" joint="{name}" kp="{kp}" kv="{kp / 10:.0f}" ctrlrange="-3 3" forcerange="-80 80"/>')
    f = config.gripper_force_n
    lines.append(
        f'<position name="gripper" joint="finger_left" kp="800" kv="10" ctrlrange="0 {FINGER_OPEN_M}" forcerange="-{f} {f}"/>'
    )
    return "\n    ".join(lines)


def build_scene_xml(config: SimConfig) -> str:
    """The MJCF of the scene for this config (structure only; placements are set per episode)."""
    table_asset, table_mat = _table_material(config)
    dt = 1.0 / (config.fps * config.physics_substeps)
    tx, ty = TABLE_CENTER_XY
    hx, hy = TABLE_HALF
    size = config.image_size
    return f"""<mujoco model="qgf_bottle_to_box">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt:.6f}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <global offwidth="{max(size, 64)}" offheight="{max(size, 64)}"/>
    <quality shadowsize="{2048 if config.shadows else 0}" offsamples="{config.msaa_samples}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <joint damping="2" armature="0.05"/>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="flat" rgb1="0.8 0.82 0.85" rgb2="0.8 0.82 0.85" width="8" height="8"/>
    <material name="floor_mat" rgba="0.5 0.5 0.52 1"/>
    {table_asset}
  </asset>
  <worldbody>
    <light name="top" pos="0.4 0.1 1.6" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6" castshadow="{str(config.shadows).lower()}"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" material="floor_mat" {_WORLD}/>
    <geom name="table" type="box" size="{hx} {hy} 0.375" pos="{tx} {ty} -0.375" {table_mat} friction="1 0.02 0.001" {_WORLD}/>
    <body name="workspace" pos="0.42 0 0.05"/>
    {_arm()}
    {_bottle(config)}
    {_box(config)}
    {_distractor(config)}
  </worldbody>
  <equality>
    <joint joint1="finger_right" joint2="finger_left" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>
  <actuator>
    {_actuators(config)}
  </actuator>
</mujoco>
"""
