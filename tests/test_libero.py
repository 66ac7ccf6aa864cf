"""The LIBERO backend: our keys and health semantics on the real LIBERO-Spatial (needs the ``libero`` extra).

Few and short: one LIBERO env per module (building a LIBERO scene costs seconds on 2 cores).
"""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data.vla import validate_vla_tensordict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

pytest.importorskip("libero", reason="the LIBERO backend needs the libero extra")

from hvla.agents.episodes import play  # noqa: E402
from hvla.agents.expert import ExpertPolicy  # noqa: E402
from hvla.data.collection import EpisodeSpec  # noqa: E402
from hvla.envs import DegradedArmEnv, EnvBackend, FailureOnset  # noqa: E402
from hvla.envs.libero import LiberoConfig, LiberoSim  # noqa: E402
from hvla.health import health_from_weakness  # noqa: E402
from hvla.keys import CAMERAS, image_key  # noqa: E402

SIZE = 64


@pytest.fixture(scope="module")
def env():
    env = DegradedArmEnv(0, backend="libero", image_size=SIZE, max_episode_steps=30, seed=0)
    yield env
    env.close()


def _reset(env: DegradedArmEnv, health: np.ndarray, init_state_id: int = 0) -> TensorDict:
    return env.reset(
        TensorDict(task_id=torch.tensor(0), init_state_id=torch.tensor(init_state_id), health=torch.tensor(health))
    )


def test_libero_speaks_our_schema(env):
    check_env_specs(env)
    td = env.rollout(2, tensordict=_reset(env, np.ones(7)), auto_reset=False)
    validate_vla_tensordict(td)
    td = td[0]
    for camera in CAMERAS:
        image = td[image_key(camera)]
        assert image.shape == (3, SIZE, SIZE) and image.dtype == torch.uint8 and image.float().std() > 5
    assert td["observation", "state"].shape == (8,) and td["observation", "health"].shape == (7,)
    assert "black bowl" in td["language_instruction"]
    # The 8-D state is LIBERO's: eef position (the table is ~0.9 m up), axis-angle, finger qpos.
    assert 0.9 < td["observation", "state"][2] < 1.4
    # Joint proprioception is robosuite's robot0_joint_pos / _vel.
    now = env.rollout(1, tensordict=_reset(env, np.ones(7)), auto_reset=False)[0]["next"]
    robot, data = env.sim._env.env.robots[0], env.sim.data  # after the reset (a hard reset rebuilds both)
    np.testing.assert_allclose(now["observation", "joint_pos"].numpy(), data.qpos[robot._ref_joint_pos_indexes], rtol=1e-6)
    np.testing.assert_allclose(now["observation", "joint_vel"].numpy(), data.qvel[robot._ref_joint_vel_indexes], rtol=1e-6)
    # The commanded torques are robosuite's, before health scales them in the actuators.
    np.testing.assert_allclose(now["observation", "joint_torque"].numpy(), robot.torques, rtol=1e-6, atol=1e-6)


def test_health_is_in_force_after_every_reset(env):
    _reset(env, np.full(7, 0.3), init_state_id=2)
    health = np.array([1.0, 0.5, 1.0, 0.0, 1.0, 1.0, 1.0])
    _reset(env, health, init_state_id=1)
    model, data = env.sim.model, env.sim.data
    np.testing.assert_allclose(model.actuator_gainprm[:7, 0], health)
    start = data.qpos[3]
    np.testing.assert_allclose(model.jnt_range[3], [start, start], atol=0.02)  # locked at the start angle
    lower, upper = model.jnt_range[1]
    assert upper - lower == pytest.approx(0.5 * 2 * 1.7628, abs=1e-6)
    push = TensorDict(action=torch.tensor([0.0, 0.0, -1.0, 0.0, 1.0, 0.0, -1.0]), health=torch.tensor(health))
    others = [0, 2, 4, 5, 6]
    before = data.qpos[others].copy()
    elbow = []
    for _ in range(10):
        env.step(push)
        elbow.append(env.sim.data.qpos[3])
    assert np.abs(np.array(elbow) - start).max() < 1e-2
    assert np.abs(env.sim.data.qpos[others] - before).max() > 1e-2  # the healthy joints did move


def test_failure_onset_on_libero(env):
    onset = TransformedEnv(env, FailureOnset(health_from_weakness(1, 0.5), onset_step=2))
    rollout = onset.rollout(5, tensordict=onset.reset(TensorDict(task_id=torch.tensor(0), init_state_id=torch.tensor(2))))
    assert rollout["next", "observation", "health"][:, 1].tolist() == [1.0, 1.0, 0.5, 0.5, 0.5]
    assert env.sim.model.actuator_gainprm[1, 0] == pytest.approx(0.5)


def test_expert_completes_a_libero_task():
    """The bowl on the stove: a grasp low on its thin wall, and a carry that clears the cabinet."""
    env = EnvBackend("libero", fast_render=True).make_env(cameras=())
    try:
        rollout = play(env, ExpertPolicy(env), EpisodeSpec(task_id=7, init_state_id=0, health=(1.0,) * 7))
        assert bool(rollout["next", "success"].any()), f"no success in {rollout.shape[0]} steps"
    finally:
        env.close()


def test_libero_bad_options_name_the_problem():
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero_nope'"):
        DegradedArmEnv(backend="libero", suite="libero_nope")
    with pytest.raises(ValueError, match="unknown cameras"):
        DegradedArmEnv(backend="libero", cameras=("frontview",))


def test_an_onset_shrinks_the_range_around_the_angle_the_joint_has(env):
    _reset(env, np.ones(7), init_state_id=1)
    push = TensorDict(action=torch.tensor([0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0]), health=torch.ones(7))
    for _ in range(5):
        env.step(push)
    angle = env.sim.data.qpos[1]
    env.sim.set_health(health_from_weakness(1, 1.0))
    np.testing.assert_allclose(env.sim.model.jnt_range[1], [angle, angle])


def test_an_init_state_is_one_scene_in_every_episode(env):
    """LIBERO's reset moves the fixtures (cabinet, stove) by centimetres; the backend puts them back, leaving numpy's RNG alone."""

    def scene() -> tuple[np.ndarray, np.ndarray]:
        _reset(env, np.ones(7), init_state_id=1)
        return env.sim.model.body_pos.copy(), env.sim.data.qpos.copy()

    rng = np.random.get_state()[1].copy()
    first = scene()
    _reset(env, np.ones(7), init_state_id=2)
    again = scene()
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    np.testing.assert_array_equal(np.random.get_state()[1], rng)


def test_the_objects_are_measured_alike_whichever_init_state_comes_first():
    """The expert's grasp geometry (its plans depend on it to the last bit) does not depend on the process's history:
    next to the cookie box (task 6) it differed between a first episode at init state 0 and one at 10."""
    first, other = LiberoSim(LiberoConfig(cameras=())), LiberoSim(LiberoConfig(cameras=()))
    try:
        first.reset(6, 0, np.ones(7))
        other.reset(6, 10, np.ones(7))
        assert other.grasp == first.grasp
    finally:
        first.close()
        other.close()


def test_a_kept_model_plays_what_a_rebuilt_one_does():
    """A reset that keeps LIBERO's model (the default) plays a rebuilt model's episode bit for bit, whatever came
    before: neither the gripper's last command nor the fixtures' placement (the cabinet of task 4) carries over."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (20, 7))  # the gripper closes and opens

    def episode_after_another(hard_reset: bool) -> tuple[np.ndarray, np.ndarray]:
        sim = LiberoSim(LiberoConfig(image_size=SIZE, cameras=("agentview",), hard_reset=hard_reset))
        try:
            sim.reset(4, 1, health_from_weakness(3, 0.5))
            for action in actions:
                sim.step(action)
            sim.reset(4, 0, np.ones(7))
            trajectory = []
            for action in actions[:10]:
                sim.step(action)
                trajectory.append(sim.data.qpos.copy())
            return np.array(trajectory), sim.images()["agentview"]
        finally:
            sim.close()

    kept, rebuilt = episode_after_another(hard_reset=False), episode_after_another(hard_reset=True)
    np.testing.assert_array_equal(kept[0], rebuilt[0])
    np.testing.assert_array_equal(kept[1], rebuilt[1])  # and the camera sees the same scene
