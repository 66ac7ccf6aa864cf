"""The simulation core shared by the TorchRL and gymnasium envs: physics, health, control, success, cameras.

Plain numpy in, numpy out. One policy step (20 Hz) runs ``physics_steps_per_action`` MuJoCo steps
(500 Hz); the operational-space controller recomputes torques every ``physics_steps_per_control``
physics steps and holds them in between (zero-order hold).
"""

import importlib
import os
import warnings
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from hvla.envs.controller import OperationalSpaceController
from hvla.envs.scene import (
    BOWL,
    BOWLS,
    FINGER_OPEN,
    FIXTURES,
    PANDA_HOME_QPOS,
    PANDA_JOINT_LIMITS,
    PANDA_TORQUE_LIMITS,
    PLATE_HEIGHT,
    scene_xml,
)
from hvla.envs.tasks import NUM_TASKS, TASKS, load_init_states
from hvla.health import NUM_JOINTS, validate_health
from hvla.keys import ACTION_DIM, CAMERAS

#: Action scaling of LIBERO's OSC_POSE: metres and radians per unit action.
POSITION_SCALE = 0.05
ROTATION_SCALE = 0.5
#: On-plate predicate: the bowl touches the plate, stands above it, within this xy distance of its centre.
ON_PLATE_XY_TOLERANCE = 0.05
#: MuJoCo warnings that mean the simulation state can no longer be trusted.
_BLOW_UP_WARNINGS = {
    w: int(getattr(mujoco.mjtWarning, w))
    for w in ("mjWARN_BADQACC", "mjWARN_BADQVEL", "mjWARN_BADQPOS", "mjWARN_BADCTRL")
}
TARGET_BOWL, DISTRACTOR_BOWL = BOWLS


@dataclass(frozen=True)
class SimConfig:
    """What the simulation renders and how it splits time."""

    image_size: int = 128
    cameras: tuple[str, ...] = CAMERAS
    physics_steps_per_action: int = 25
    physics_steps_per_control: int = 5

    def __post_init__(self) -> None:
        unknown = set(self.cameras) - set(CAMERAS)
        if unknown:
            raise ValueError(f"unknown cameras {sorted(unknown)}; available: {CAMERAS}")
        if self.physics_steps_per_action % self.physics_steps_per_control:
            raise ValueError(
                "physics_steps_per_action must be a multiple of physics_steps_per_control, got "
                f"{self.physics_steps_per_action} and {self.physics_steps_per_control}"
            )


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle (angle in [0, pi]) of a MuJoCo (w, x, y, z) quaternion."""
    w, xyz = quat[0], quat[1:]
    if w < 0:
        w, xyz = -w, -xyz
    sin_half = np.linalg.norm(xyz)
    if sin_half < 1e-9:
        return np.zeros(3)
    return xyz / sin_half * 2.0 * np.arctan2(sin_half, w)


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis times angle)."""
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return np.eye(3)
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def shrink_ranges(limits: np.ndarray, centre: np.ndarray, health: np.ndarray) -> np.ndarray:
    """Joint ranges [c + h (lo - c), c + h (hi - c)]: each [lo, hi] shrinks towards the angle c (inside it)."""
    centre = np.asarray(centre)[:, None]
    return centre + np.asarray(health)[:, None] * (np.asarray(limits) - centre)


def updated_range_centres(centres: np.ndarray, joint_angles: np.ndarray, old_health: np.ndarray, new_health: np.ndarray) -> np.ndarray:
    """The angles the ranges shrink towards after a health change: the current angle of each joint whose health changed.

    A joint whose health changes mid-episode keeps its angle inside its new range, so the limit
    constraint never throws it back (a weakening motor does not move its joint); the others keep their ranges.
    """
    return np.where(np.asarray(new_health) != np.asarray(old_health), joint_angles, centres)


def checked_action(action: np.ndarray) -> np.ndarray:
    """``action`` as a float64 (7,) array clipped to [-1, 1]; ValueError if its shape is wrong or it is not finite."""
    action = np.asarray(action, dtype=np.float64)
    if action.shape != (ACTION_DIM,):
        raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
    if not np.all(np.isfinite(action)):
        raise ValueError(f"action must be finite, got {action.tolist()}")
    return np.clip(action, -1.0, 1.0)


def physics_ok(data: mujoco.MjData) -> bool:
    """False (with a RuntimeWarning) if MuJoCo warned of a blow-up or the state is not finite."""
    counts = data.warning.number
    bad = [name for name, index in _BLOW_UP_WARNINGS.items() if counts[index] > 0]
    if bad or not np.all(np.isfinite(data.qpos)):
        warnings.warn(f"physics blew up (warnings: {bad or 'NaN state'}); the episode is truncated", RuntimeWarning, stacklevel=2)
        return False
    return True


@dataclass(frozen=True)
class GraspGeometry:
    """What the scripted expert needs to know of the objects (m): bowl rim radius and height, plate top, and
    where on the wall the fingers close (``grasp_depth`` below the rim, ``grasp_inset`` inside its radius)."""

    bowl_rim_radius: float
    bowl_height: float
    plate_height: float
    grasp_depth: float = 0.012
    grasp_inset: float = 0.004

    @classmethod
    def measure(
        cls, model: mujoco.MjModel, data: mujoco.MjData, bowl_body: int, plate_body: int, **grasp: float
    ) -> "GraspGeometry":
        """From the collision geoms' bounding boxes, in each body's own frame (so a tilted bowl measures as an upright one)."""

        def extent(body: int) -> tuple[np.ndarray, np.ndarray]:
            signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
            body_mat = data.xmat[body].reshape(3, 3)
            corners = []
            for g in range(model.ngeom):
                if model.geom_bodyid[g] == body and model.geom_contype[g]:
                    local = model.geom_aabb[g, :3] + signs * model.geom_aabb[g, 3:]
                    world = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
                    corners.append((world - data.xpos[body]) @ body_mat)
            corners = np.concatenate(corners)
            return corners.min(axis=0), corners.max(axis=0)

        (bowl_low, bowl_high), (_, plate_high) = extent(bowl_body), extent(plate_body)
        return cls(float(np.mean(bowl_high[:2] - bowl_low[:2]) / 2), float(bowl_high[2]), float(plate_high[2]), **grasp)


def make_gl_context(width: int, height: int) -> "mujoco.GLContext":
    """An offscreen OpenGL context, made current: EGL unless ``MUJOCO_GL`` names another backend.

    ``mujoco.GLContext`` is fixed when ``mujoco`` is first imported, so it ignores a ``MUJOCO_GL``
    set afterwards (by ``import hvla`` after ``import torchrl.envs``, say) and falls back to GLFW,
    which needs a display. Reading the variable here makes rendering independent of import order.
    """
    backend = os.environ.get("MUJOCO_GL", "egl").lower().strip()
    if backend in ("egl", "osmesa"):
        context_class = importlib.import_module(f"mujoco.{backend}").GLContext
    else:  # a windowed backend the user asked for, as mujoco resolved it
        context_class = mujoco.GLContext
    context = context_class(width, height)
    context.make_current()
    return context


class MultiCameraRenderer:
    """Renders several fixed cameras side by side in one offscreen pass with one read-back.

    The images are pixel-identical to one ``mujoco.Renderer`` call per camera (tested), and
    cheaper in software GL, where per-call overhead is a large part of a small frame
    (``benchmarks/env_throughput.py`` compares).
    Needs an offscreen framebuffer ``size * len(cameras)`` wide (``scene_xml`` sizes it).
    """

    def __init__(self, model: mujoco.MjModel, size: int, cameras: tuple[str, ...]) -> None:
        self.size = size
        self._gl_context = make_gl_context(size * len(cameras), size)
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=10_000)
        self._option, self._perturb, self._camera = mujoco.MjvOption(), mujoco.MjvPerturb(), mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera_ids = [model.camera(name).id for name in cameras]
        self._pixels = np.empty((size, size * len(cameras), 3), dtype=np.uint8)

    def render(self, model: mujoco.MjModel, data: mujoco.MjData) -> list[np.ndarray]:
        """uint8 [3, size, size] per camera, in the constructor's order."""
        self._gl_context.make_current()
        size = self.size
        for slot, camera_id in enumerate(self._camera_ids):
            self._camera.fixedcamid = camera_id
            mujoco.mjv_updateScene(
                model, data, self._option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
            )
            mujoco.mjr_render(mujoco.MjrRect(slot * size, 0, size, size), self._scene, self._context)
        mujoco.mjr_readPixels(self._pixels, None, mujoco.MjrRect(0, 0, self._pixels.shape[1], size), self._context)
        upright = self._pixels[::-1]  # OpenGL reads bottom-up
        return [np.ascontiguousarray(upright[:, i * size : (i + 1) * size].transpose(2, 0, 1)) for i in range(len(self._camera_ids))]

    def close(self) -> None:
        self._context.free()
        self._gl_context.free()


class Simulation(Protocol):
    """What :class:`~hvla.envs.DegradedArmEnv` and the scripted expert need of a simulation backend.

    :class:`ArmSim` (our suite) and :class:`hvla.envs.libero.LiberoSim` implement it; the arm's
    seven joints are the first entries of ``qpos`` / ``qvel`` in both.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    health: np.ndarray
    task_id: int | None
    num_tasks: int
    init_states_per_task: int
    tcp_site: int
    #: The column of the TCP frame along which the fingers close.
    finger_axis: int
    #: The pick-and-place objects (None where a task has no On(target, support) goal).
    target_body: int | None
    plate_body: int | None
    grasp: GraspGeometry | None
    osc_kp: float
    torque_limits: np.ndarray

    @property
    def instruction(self) -> str: ...
    def instruction_of(self, task_id: int) -> str: ...
    def joint_ranges(self, health: np.ndarray) -> np.ndarray: ...
    def set_health(self, health: np.ndarray) -> None: ...
    def reset(self, task_id: int, init_state_id: int, health: np.ndarray) -> None: ...
    def step(self, action: np.ndarray) -> bool: ...
    def success(self) -> bool: ...
    def state(self) -> np.ndarray: ...
    def joint_torques(self) -> np.ndarray: ...
    def images(self) -> dict[str, np.ndarray]: ...
    def close(self) -> None: ...


class ArmSim:
    """The degraded 7-DoF arm on one LIBERO-Spatial-like task."""

    def __init__(self, config: SimConfig = SimConfig()) -> None:
        self.config = config
        self.model = mujoco.MjModel.from_xml_string(scene_xml(config.image_size))
        self.data = mujoco.MjData(self.model)
        self.controller = OperationalSpaceController(
            self.model, "tcp", np.asarray(PANDA_HOME_QPOS), np.asarray(PANDA_TORQUE_LIMITS)
        )
        self._gear = self.model.actuator_gainprm[:NUM_JOINTS, 0].copy()
        self.tcp_site = self.model.site("tcp").id
        self._mocap = [self.model.body(name).mocapid[0] for name in FIXTURES]
        self._bowl_qpos = [self.model.joint(name).qposadr[0] for name in BOWLS]
        self.target_body = self.model.body(TARGET_BOWL).id
        self.plate_body = self.model.body("plate").id
        self._finger_qpos = [self.model.joint(name).qposadr[0] for name in ("finger_left", "finger_right")]
        self._renderer = (
            MultiCameraRenderer(self.model, config.image_size, config.cameras) if config.cameras else None
        )
        self.health = np.ones(NUM_JOINTS)
        self._range_centres = np.asarray(PANDA_HOME_QPOS, dtype=np.float64)
        self.task_id = 0
        self.num_tasks = NUM_TASKS
        self.init_states_per_task = load_init_states()["fixtures"].shape[1]
        self.grasp = GraspGeometry(BOWL.rim_radius, BOWL.height, PLATE_HEIGHT)
        self.osc_kp = self.controller.gains.kp
        self.finger_axis = 1
        self.torque_limits = np.asarray(PANDA_TORQUE_LIMITS)
        self._goal_pos = np.zeros(3)
        self._goal_mat = np.eye(3)

    # -- health -----------------------------------------------------------------------------
    def joint_ranges(self, health: np.ndarray) -> np.ndarray:
        """The joint ranges under ``health``: the Panda's, shrunk towards the home posture (or, for a joint
        whose health changed mid-episode, towards its angle at that moment)."""
        return shrink_ranges(PANDA_JOINT_LIMITS, self._range_centres, health)

    def set_health(self, health: np.ndarray) -> None:
        """Scale each motor's torque by h_j and shrink its range towards the angle it has now (h_j = 0 locks it there)."""
        health = validate_health(health)
        self._range_centres = updated_range_centres(self._range_centres, self.data.qpos[:NUM_JOINTS], self.health, health)
        self._apply_health(health)

    def _apply_health(self, health: np.ndarray) -> None:
        self.health = health
        self.model.jnt_range[:NUM_JOINTS] = self.joint_ranges(health)
        self.model.actuator_gainprm[:NUM_JOINTS, 0] = self._gear * health

    # -- episode ----------------------------------------------------------------------------
    def reset(self, task_id: int, init_state_id: int, health: np.ndarray) -> None:
        """Load a task's init state with the arm at home and the given health (ranges shrunk towards home)."""
        if not 0 <= task_id < NUM_TASKS:
            raise ValueError(f"task_id must be in 0..{NUM_TASKS - 1}, got {task_id}")
        init_states = load_init_states()
        if not 0 <= init_state_id < self.init_states_per_task:
            raise ValueError(f"init_state_id must be in 0..{self.init_states_per_task - 1}, got {init_state_id}")
        health = validate_health(health)
        self.task_id = task_id
        self._range_centres = np.asarray(PANDA_HOME_QPOS, dtype=np.float64)
        self._apply_health(health)
        mujoco.mj_resetData(self.model, self.data)
        data = self.data
        data.qpos[:NUM_JOINTS] = PANDA_HOME_QPOS
        data.qpos[self._finger_qpos] = (FINGER_OPEN, -FINGER_OPEN)
        data.ctrl[NUM_JOINTS:] = (FINGER_OPEN, -FINGER_OPEN)
        for mocap, (x, y, yaw) in zip(self._mocap, init_states["fixtures"][task_id, init_state_id], strict=True):
            data.mocap_pos[mocap] = (x, y, 0.0)
            data.mocap_quat[mocap] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        for address, qpos in zip(self._bowl_qpos, init_states["bowls"][task_id, init_state_id], strict=True):
            data.qpos[address : address + 7] = qpos
        mujoco.mj_forward(self.model, data)

    @staticmethod
    def instruction_of(task_id: int) -> str:
        return TASKS[task_id].instruction

    @property
    def instruction(self) -> str:
        return self.instruction_of(self.task_id)

    def step(self, action: np.ndarray) -> bool:
        """Apply one 7-D action in [-1, 1]; return False if the physics blew up (NaN state or MuJoCo warning)."""
        action = checked_action(action)
        data = self.data
        # LIBERO's OSC_POSE: the goal is the current pose moved by the scaled delta (world frame).
        self._goal_pos = data.site_xpos[self.tcp_site] + POSITION_SCALE * action[:3]
        self._goal_mat = axis_angle_to_matrix(ROTATION_SCALE * action[3:6]) @ data.site_xmat[self.tcp_site].reshape(3, 3)
        opening = FINGER_OPEN * (1.0 - action[6]) / 2.0
        data.ctrl[NUM_JOINTS:] = (opening, -opening)
        hold = self.config.physics_steps_per_control
        for _ in range(self.config.physics_steps_per_action // hold):
            data.ctrl[:NUM_JOINTS] = self.controller.torques(data, self._goal_pos, self._goal_mat)
            mujoco.mj_step(self.model, data, nstep=hold)
        return physics_ok(data)

    # -- observations -----------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """8-D proprioception, as LIBERO: eef position, eef axis-angle, finger qpos."""
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, self.data.site_xmat[self.tcp_site])
        return np.concatenate(
            [self.data.site_xpos[self.tcp_site], quat_to_axis_angle(quat), self.data.qpos[self._finger_qpos]]
        ).astype(np.float32)

    def joint_torques(self) -> np.ndarray:
        """The torques [7] the controller last commanded the arm's motors (zero before the first step), before health scales them."""
        return self.data.ctrl[:NUM_JOINTS].copy()

    def images(self) -> dict[str, np.ndarray]:
        """uint8 [3, H, W] per configured camera (none if ``SimConfig.cameras`` is empty)."""
        if self._renderer is None:
            return {}
        return dict(zip(self.config.cameras, self._renderer.render(self.model, self.data), strict=True))

    def success(self) -> bool:
        """The target bowl is on the plate (LIBERO's On): in contact, above it, close to its centre in xy."""
        data = self.data
        bowl_pos = data.xpos[self.target_body]
        plate_pos = data.xpos[self.plate_body]
        if bowl_pos[2] < plate_pos[2] + PLATE_HEIGHT - 0.01:
            return False
        if np.linalg.norm(bowl_pos[:2] - plate_pos[:2]) > ON_PLATE_XY_TOLERANCE:
            return False
        bodies = self.model.geom_bodyid[data.contact.geom[: data.ncon]]
        touching = ((bodies[:, 0] == self.target_body) & (bodies[:, 1] == self.plate_body)) | (
            (bodies[:, 1] == self.target_body) & (bodies[:, 0] == self.plate_body)
        )
        return bool(touching.any())

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
