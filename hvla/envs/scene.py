"""The MJCF scene, written from MuJoCo primitives: a Panda-kinematics arm, a table, two bowls and landmarks.

The arm follows the Franka Panda's modified Denavit-Hartenberg table (link offsets, joint
axes and joint limits of the real robot), with torque motors at the Panda's torque limits and
a parallel-jaw gripper with position-servoed fingers. The objects are those of LIBERO-Spatial:
two identical black bowls, a plate, a ramekin, a cookie box, a wooden cabinet with an open top
drawer and a flat stove. Fixtures are mocap bodies (static, placed per task and init state);
the bowls are free bodies.

Visual settings are chosen for software rendering: no shadows, no multisampling, no
reflections, no skybox, no visible planes, coarse tessellation (see ``benchmarks/env_throughput.py``).
Boxes are drawn as 12 triangles (``numquads="1"``; MuJoCo's default splits each face into 4x4
quads for per-vertex lighting): the lights are directional without specular, so a face's shade
is constant anyway; it makes a two-camera frame cheaper and changes only edge tie-breaks.
"""

from dataclasses import dataclass

import numpy as np

from hvla.keys import CAMERAS

#: Panda modified-DH parameters (a_{i-1}, d_i, alpha_{i-1}) for joints 1..7, then the flange.
PANDA_DH: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
PANDA_FLANGE_D = 0.107
#: Tool centre point (between the fingertips) along the flange z axis, as Franka's default EE frame.
PANDA_TCP_D = 0.1034
#: The hand is mounted rotated -45 degrees about the flange z axis.
PANDA_HAND_YAW = -np.pi / 4
PANDA_JOINT_LIMITS: tuple[tuple[float, float], ...] = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
PANDA_TORQUE_LIMITS: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
PANDA_LINK_MASSES: tuple[float, ...] = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)
#: Home configuration (robosuite's Panda ``init_qpos``, used by LIBERO).
PANDA_HOME_QPOS: tuple[float, ...] = (0.0, np.pi / 16, 0.0, -5 * np.pi / 6, 0.0, np.pi - 0.2, np.pi / 4)
FINGER_OPEN = 0.04
#: The arm's base stands on a pedestal this high above the table top (z = 0), like LIBERO's mounted Panda.
ROBOT_BASE_HEIGHT = 0.12

#: Collision groups: static scene collides with everything movable, the arm does not collide with itself.
_STATIC = 'contype="1" conaffinity="0"'
_ROBOT = 'contype="2" conaffinity="1"'
_OBJECT = 'contype="1" conaffinity="3"'


@dataclass(frozen=True)
class BowlGeometry:
    """A bowl from primitives: a disc bottom and a ring of tilted wall plates."""

    bottom_radius: float = 0.04
    rim_radius: float = 0.065
    height: float = 0.045
    wall_thickness: float = 0.006
    walls: int = 14
    mass: float = 0.2


BOWL = BowlGeometry()
PLATE_RADIUS = 0.09
PLATE_HEIGHT = 0.012
RAMEKIN_RADIUS = 0.045
RAMEKIN_HEIGHT = 0.05
COOKIE_BOX_HALF = (0.06, 0.09, 0.03)
STOVE_HALF = (0.10, 0.10, 0.012)
CABINET_HALF = (0.11, 0.13, 0.09)
#: Top drawer: an open tray pulled out of the cabinet towards the robot (-x of the cabinet frame).
DRAWER_FLOOR_HEIGHT = 0.075
DRAWER_HALF = (0.09, 0.11)
DRAWER_WALL_HEIGHT = 0.025

#: Height of each fixture's top surface above the table: where a bowl resting on it stands.
SUPPORT_HEIGHTS: dict[str, float] = {
    "table": 0.0,
    "plate": PLATE_HEIGHT,
    "ramekin": RAMEKIN_HEIGHT,
    "cookie_box": 2 * COOKIE_BOX_HALF[2],
    "stove": 2 * STOVE_HALF[2],
    "cabinet_top": 2 * CABINET_HALF[2],
    "cabinet_drawer": DRAWER_FLOOR_HEIGHT + 0.004,
}
FIXTURES: tuple[str, ...] = ("plate", "ramekin", "cookie_box", "cabinet", "stove")
BOWLS: tuple[str, ...] = ("bowl_a", "bowl_b")


def _vec(values) -> str:
    return " ".join(f"{float(v):.12g}" for v in values)


def _rot_x_quat(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0])


def _look_at_xyaxes(position: np.ndarray, target: np.ndarray) -> str:
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return _vec([*right, *up])


def _capsule(start, end, radius: float, mass: float, rgba: str = "0.95 0.95 0.95 1") -> str:
    return (
        f'<geom type="capsule" fromto="{_vec([*start, *end])}" size="{radius}" mass="{mass:.4g}" '
        f'rgba="{rgba}" {_ROBOT}/>'
    )


# Link geometry in each link's own (DH) frame: capsules roughly covering the Panda's shells.
_LINK_GEOMS: tuple[tuple[tuple, ...], ...] = (
    (((0, 0, -0.19), (0, 0, -0.03), 0.06),),
    (((0, 0, -0.06), (0, 0, 0.06), 0.06), ((0, 0, 0), (0, -0.18, 0), 0.06)),
    (((0, 0, -0.13), (0, 0, -0.02), 0.055), ((0, 0, 0), (0.0825, 0, 0), 0.05)),
    (((0, 0, -0.05), (0, 0, 0.05), 0.055), ((0, 0, 0), (-0.0825, 0.10, 0), 0.05)),
    (((0, 0, -0.27), (0, 0, -0.02), 0.045),),
    (((0, 0, -0.04), (0, 0, 0.03), 0.045), ((0, 0, 0), (0.088, 0, 0), 0.042)),
    (((0, 0, -0.01), (0, 0, 0.07), 0.04),),
)


def _arm_xml() -> str:
    """The 7 links nested as MJCF bodies, then the hand, fingers, TCP site and wrist camera."""
    parts: list[str] = []
    for index, ((a, d, alpha), (low, high), mass, geoms) in enumerate(
        zip(PANDA_DH, PANDA_JOINT_LIMITS, PANDA_LINK_MASSES, _LINK_GEOMS, strict=True)
    ):
        pos = (a, -d * np.sin(alpha), d * np.cos(alpha))
        geom_xml = "".join(_capsule(s, e, r, mass / len(geoms)) for s, e, r in geoms)
        parts.append(
            f'<body name="link{index + 1}" pos="{_vec(pos)}" quat="{_vec(_rot_x_quat(alpha))}">'
            f'<joint name="joint{index}" type="hinge" axis="0 0 1" range="{low} {high}" '
            f'limited="true" class="arm_joint"/>{geom_xml}'
        )
    hand_quat = _vec([np.cos(PANDA_HAND_YAW / 2), 0, 0, np.sin(PANDA_HAND_YAW / 2)])
    finger_pad = 'type="box" size="0.009 0.007 0.024" friction="1.5 0.02 0.001" condim="4" rgba="0.2 0.2 0.2 1"'
    parts.append(
        f'<body name="hand" pos="0 0 {PANDA_FLANGE_D}" quat="{hand_quat}">'
        f'<geom type="box" pos="0 0 0.03" size="0.025 0.095 0.022" mass="0.73" rgba="0.95 0.95 0.95 1" {_ROBOT}/>'
        f'<site name="tcp" pos="0 0 {PANDA_TCP_D}" size="0.005" rgba="1 0 0 0"/>'
        '<camera name="wrist" pos="0.07 0 0.02" xyaxes="0 -1 0 -1 0 0" fovy="75"/>'
        '<body name="finger_left" pos="0 0 0.0584">'
        f'<joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" class="finger"/>'
        f'<geom {finger_pad} pos="0 0.007 0.026" mass="0.015" {_ROBOT}/></body>'
        '<body name="finger_right" pos="0 0 0.0584">'
        f'<joint name="finger_right" type="slide" axis="0 1 0" range="-{FINGER_OPEN} 0" class="finger"/>'
        f'<geom {finger_pad} pos="0 -0.007 0.026" mass="0.015" {_ROBOT}/></body>'
        "</body>"
    )
    return "".join(parts) + "</body>" * len(PANDA_DH)


def _bowl_xml(name: str) -> str:
    g = BOWL
    wall_mass = 0.7 * g.mass / g.walls
    tilt = np.arctan2(g.rim_radius - g.bottom_radius, g.height)
    slant = np.hypot(g.rim_radius - g.bottom_radius, g.height)
    mid_radius = 0.5 * (g.rim_radius + g.bottom_radius)
    half_width = np.pi * mid_radius / g.walls * 1.08
    walls = []
    for k in range(g.walls):
        yaw = 2 * np.pi * k / g.walls
        # Each plate's normal points radially; its top leans outward about its tangent axis.
        yaw_quat = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        tilt_quat = np.array([np.cos(tilt / 2), 0, np.sin(tilt / 2), 0])
        combined = _quat_mul(yaw_quat, tilt_quat)
        # Walls stand on the bottom disc, clear of the support: only the disc touches what the bowl rests on.
        pos = (mid_radius * np.cos(yaw), mid_radius * np.sin(yaw), 0.5 * g.height + 0.004)
        walls.append(
            f'<geom type="box" pos="{_vec(pos)}" quat="{_vec(combined)}" '
            f'size="{g.wall_thickness / 2} {half_width:.4f} {slant / 2:.4f}" mass="{wall_mass:.4g}" '
            f'class="bowl"/>'
        )
    return (
        f'<body name="{name}"><freejoint name="{name}"/>'
        f'<geom type="cylinder" pos="0 0 0.003" size="{g.bottom_radius} 0.003" mass="{0.3 * g.mass:.4g}" class="bowl"/>'
        + "".join(walls)
        + "</body>"
    )


def _quat_mul(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = r
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _fixtures_xml() -> str:
    cx, cy, cz = CABINET_HALF
    dx, dy = DRAWER_HALF
    drawer_x = -cx - dx + 0.02
    wall = DRAWER_WALL_HEIGHT
    floor = DRAWER_FLOOR_HEIGHT
    wood = 'rgba="0.55 0.35 0.18 1"'
    return (
        '<body name="plate" mocap="true">'
        f'<geom name="plate" type="cylinder" size="{PLATE_RADIUS} {PLATE_HEIGHT / 2}" pos="0 0 {PLATE_HEIGHT / 2}" '
        f'rgba="0.92 0.92 0.9 1" {_STATIC}/></body>'
        '<body name="ramekin" mocap="true">'
        f'<geom type="cylinder" size="{RAMEKIN_RADIUS} {RAMEKIN_HEIGHT / 2}" pos="0 0 {RAMEKIN_HEIGHT / 2}" '
        f'rgba="0.85 0.8 0.65 1" {_STATIC}/></body>'
        '<body name="cookie_box" mocap="true">'
        f'<geom type="box" size="{_vec(COOKIE_BOX_HALF)}" pos="0 0 {COOKIE_BOX_HALF[2]}" '
        f'rgba="0.8 0.25 0.2 1" {_STATIC}/></body>'
        '<body name="stove" mocap="true">'
        f'<geom type="box" size="{_vec(STOVE_HALF)}" pos="0 0 {STOVE_HALF[2]}" rgba="0.25 0.25 0.28 1" {_STATIC}/>'
        f'<geom type="cylinder" size="0.06 0.001" pos="0 0 {2 * STOVE_HALF[2] + 0.001}" rgba="0.7 0.15 0.1 1" '
        'contype="0" conaffinity="0"/></body>'
        '<body name="cabinet" mocap="true">'
        f'<geom type="box" size="{cx} {cy} {cz - floor / 2 - 0.02}" pos="0 0 {cz + floor / 2 + 0.02}" {wood} {_STATIC}/>'
        f'<geom type="box" size="{cx} {cy} {floor / 2 - 0.005}" pos="0 0 {floor / 2 - 0.005}" {wood} {_STATIC}/>'
        f'<geom type="box" size="{dx} {dy} 0.004" pos="{drawer_x} 0 {floor}" {wood} {_STATIC}/>'
        f'<geom type="box" size="0.005 {dy} {wall / 2}" pos="{drawer_x - dx} 0 {floor + wall / 2}" {wood} {_STATIC}/>'
        f'<geom type="box" size="{dx} 0.005 {wall / 2}" pos="{drawer_x} {dy} {floor + wall / 2}" {wood} {_STATIC}/>'
        f'<geom type="box" size="{dx} 0.005 {wall / 2}" pos="{drawer_x} {-dy} {floor + wall / 2}" {wood} {_STATIC}/>'
        "</body>"
    )


#: Where the drawer's centre sits in the cabinet frame (bowls "in the top drawer" stand there).
DRAWER_OFFSET_X = -CABINET_HALF[0] - DRAWER_HALF[0] + 0.02


def scene_xml(image_size: int = 128) -> str:
    """The full MJCF document. ``image_size`` sizes the offscreen framebuffer."""
    agent_pos = np.array([1.25, 0.0, 0.95])
    agent_xyaxes = _look_at_xyaxes(agent_pos, np.array([0.55, 0.0, 0.0]))
    framebuffer = max(image_size * len(CAMERAS), 256)  # the cameras render side by side
    return f"""
<mujoco model="hvla_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" iterations="30" ls_iterations="10">
    <flag warmstart="enable" multiccd="enable"/>
  </option>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="10" numstacks="4" numquads="1"/>
    <global offwidth="{framebuffer}" offheight="{framebuffer}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <map znear="0.01"/>
  </visual>
  <default>
    <joint damping="0.5" armature="0.1"/>
    <geom solref="0.004 1"/>
    <default class="arm_joint"><joint solreflimit="0.004 1" solimplimit="0.95 0.99 0.001"/></default>
    <default class="finger"><joint damping="5" armature="0.01" frictionloss="0"/></default>
    <default class="bowl"><geom rgba="0.05 0.05 0.05 1" friction="1.2 0.01 0.001" condim="4" {_OBJECT}/></default>
  </default>
  <worldbody>
    <light name="key" pos="0.6 0.4 2.0" dir="-0.2 -0.1 -1" directional="true" castshadow="false"
           diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <geom name="floor" type="box" size="3 3 0.01" pos="0 0 -0.81" rgba="0.35 0.33 0.3 1" contype="0" conaffinity="0"/>
    <!-- Collision: a plane (cheap, stable multi-point contacts), hidden (group 3) since software
         renderers tessellate planes into many triangles. The visible table is the box below. -->
    <geom name="table" type="plane" size="0.525 0.6 0.01" pos="0.675 0 0" group="3"
          friction="1 0.01 0.001" {_STATIC}/>
    <geom name="table_body" type="box" size="0.525 0.6 0.02" pos="0.675 0 -0.021" rgba="0.72 0.6 0.45 1"
          contype="0" conaffinity="0"/>
    <geom name="pedestal" type="cylinder" size="0.09 {(0.8 + ROBOT_BASE_HEIGHT) / 2}" pos="0 0 {(ROBOT_BASE_HEIGHT - 0.8) / 2}" rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
    <camera name="agentview" pos="{_vec(agent_pos)}" xyaxes="{agent_xyaxes}" fovy="45"/>
    <body name="link0" pos="0 0 {ROBOT_BASE_HEIGHT}">
      <geom type="cylinder" size="0.07 0.07" pos="0 0 0.07" mass="0.63" rgba="0.95 0.95 0.95 1" {_ROBOT}/>
      {_arm_xml()}
    </body>
    {_fixtures_xml()}
    {_bowl_xml(BOWLS[0])}
    {_bowl_xml(BOWLS[1])}
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <actuator>
    {"".join(f'<motor name="motor{j}" joint="joint{j}" ctrlrange="-{t} {t}"/>' for j, t in enumerate(PANDA_TORQUE_LIMITS))}
    <position name="finger_left" joint="finger_left" kp="1500" kv="20" ctrlrange="0 {FINGER_OPEN}" forcerange="-40 40"/>
    <position name="finger_right" joint="finger_right" kp="1500" kv="20" ctrlrange="-{FINGER_OPEN} 0" forcerange="-40 40"/>
  </actuator>
</mujoco>
"""
