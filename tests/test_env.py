"""The degraded arm: kinematics, health semantics, TorchRL interface, success predicate, bad input."""

import os
import subprocess
import sys
import types
import warnings
from functools import partial

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data.vla import validate_vla_tensordict
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from hvla.envs import GYM_ID, TASKS, DegradedArmEnv, EnvBackend, FailureOnset, FixedHealth, RandomHealth
from hvla.envs.scene import (
    PANDA_DH,
    PANDA_FLANGE_D,
    PANDA_HAND_YAW,
    PANDA_HOME_QPOS,
    PANDA_JOINT_LIMITS,
    PANDA_TCP_D,
    PLATE_HEIGHT,
    ROBOT_BASE_HEIGHT,
)
from hvla.envs.sim import ArmSim, SimConfig, make_gl_context
from hvla.envs.tasks import INIT_STATES_PATH, generate_init_states, load_init_states
from hvla.health import health_from_weakness
from hvla.keys import image_key


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _trans(x: float = 0.0, z: float = 0.0) -> np.ndarray:
    out = np.eye(4)
    out[0, 3], out[2, 3] = x, z
    return out


def panda_forward_kinematics(qpos: np.ndarray) -> np.ndarray:
    """Craig's modified DH chain of the Panda, base on its pedestal, to the tool centre point."""
    pose = _trans(z=ROBOT_BASE_HEIGHT)
    for (a, d, alpha), q in zip(PANDA_DH, qpos, strict=True):
        pose = pose @ _rot_x(alpha) @ _trans(x=a) @ _rot_z(q) @ _trans(z=d)
    return pose @ _trans(z=PANDA_FLANGE_D) @ _rot_z(PANDA_HAND_YAW) @ _trans(z=PANDA_TCP_D)


@pytest.fixture
def sim():
    arm = ArmSim(SimConfig(cameras=()))
    yield arm
    arm.close()


def test_home_pose_matches_panda_forward_kinematics(sim):
    sim.reset(0, 0, np.ones(7))
    expected = panda_forward_kinematics(np.asarray(PANDA_HOME_QPOS))
    np.testing.assert_allclose(sim.data.site_xpos[sim.tcp_site], expected[:3, 3], atol=1e-9)
    np.testing.assert_allclose(sim.data.site_xmat[sim.tcp_site].reshape(3, 3), expected[:3, :3], atol=1e-9)
    # And at a random configuration: the MJCF chain is the DH chain everywhere.
    qpos = np.random.default_rng(0).uniform(*np.asarray(PANDA_JOINT_LIMITS).T)
    sim.data.qpos[:7] = qpos
    mujoco.mj_kinematics(sim.model, sim.data)
    np.testing.assert_allclose(sim.data.site_xpos[sim.tcp_site], panda_forward_kinematics(qpos)[:3, 3], atol=1e-9)


def test_osc_moves_the_end_effector_along_the_commanded_axis(sim):
    sim.reset(2, 0, np.ones(7))
    start = sim.state()
    for _ in range(10):
        assert sim.step(np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
    moved = sim.state()[:3] - start[:3]
    assert moved[1] > 0.08  # ~0.015 m per step at full command, like robosuite's OSC_POSE
    assert abs(moved[0]) < 0.02 and abs(moved[2]) < 0.02


def test_range_shrinks_towards_home(sim):
    health = np.array([1.0, 0.5, 0.25, 0.8, 1.0, 0.0, 0.6])
    sim.reset(0, 0, health)
    home = np.asarray(PANDA_HOME_QPOS)
    limits = np.asarray(PANDA_JOINT_LIMITS)
    expected = home[:, None] + health[:, None] * (limits - home[:, None])
    np.testing.assert_allclose(sim.model.jnt_range[:7], expected)
    np.testing.assert_allclose(sim.model.jnt_range[1], [home[1] + 0.5 * (limits[1, 0] - home[1]), home[1] + 0.5 * (limits[1, 1] - home[1])])


def _drive(sim: ArmSim, steps: int, seed: int = 0) -> np.ndarray:
    """Push the arm around with saturated random commands; return the joint trajectory."""
    rng = np.random.default_rng(seed)
    trajectory = []
    for _ in range(steps):
        sim.step(np.sign(rng.uniform(-1, 1, 7)))
        trajectory.append(sim.data.qpos[:7].copy())
    return np.array(trajectory)


@pytest.mark.parametrize("joint", [1, 3, 5])
def test_locked_joint_does_not_move(sim, joint):
    sim.reset(2, 0, health_from_weakness(joint, 1.0))
    trajectory = _drive(sim, 40)
    assert np.abs(trajectory[:, joint] - PANDA_HOME_QPOS[joint]).max() < 1e-3
    other = 0 if joint != 0 else 2
    assert np.ptp(trajectory[:, other]) > 0.05  # the other joints still move


def test_degraded_joint_stays_in_its_shrunk_range(sim):
    sim.reset(2, 0, health_from_weakness(3, 0.9))  # elbow at h = 0.1
    trajectory = _drive(sim, 40, seed=1)
    low, high = sim.model.jnt_range[3]
    assert trajectory[:, 3].min() > low - 5e-3 and trajectory[:, 3].max() < high + 5e-3


def _joints_after_a_push(sim: ArmSim, steps: int = 20) -> np.ndarray:
    """Reset healthy and push the arm far from home with one saturated command; return the joint trajectory."""
    sim.reset(2, 0, np.ones(7))
    return np.array([sim.step(np.array([-1.0, 1.0, -1.0, 0.5, 0.0, 0.0, -1.0])) and sim.data.qpos[:7].copy() for _ in range(steps)])


@pytest.mark.parametrize("joint, weakness", [(0, 0.7), (1, 0.7), (4, 0.9), (5, 1.0)])
def test_an_onset_moves_no_joint_faster_than_the_healthy_arm(sim, joint, weakness):
    def fastest_joint_step(onset: np.ndarray | None) -> float:
        """The largest per-step joint displacement over a push, then (after the onset) 10 zero commands."""
        pushed = _joints_after_a_push(sim)
        if onset is not None:
            sim.set_health(onset)
        held = np.array([sim.step(np.zeros(7)) and sim.data.qpos[:7].copy() for _ in range(10)])
        return float(np.abs(np.diff(np.concatenate([pushed, held]), axis=0)).max())

    assert fastest_joint_step(health_from_weakness(joint, weakness)) <= fastest_joint_step(None)


def test_a_joint_failing_mid_episode_stays_where_it_failed(sim):
    angle = _joints_after_a_push(sim)[-1, 1]
    sim.set_health(health_from_weakness(1, 1.0))
    np.testing.assert_allclose(sim.model.jnt_range[1], [angle, angle])
    assert np.abs(_drive(sim, 20, seed=4)[:, 1] - angle).max() < 1e-3


def test_motor_torque_scales_with_health(sim):
    health = np.array([1.0, 0.5, 1.0, 0.3, 1.0, 1.0, 0.0])
    sim.reset(2, 0, health)
    sim.step(np.array([0.5, -0.5, 0.5, 0.2, 0.2, 0.2, 0.0]))
    np.testing.assert_allclose(sim.data.actuator_force[:7], health * sim.data.ctrl[:7], atol=1e-9)
    assert np.abs(sim.data.ctrl[:7]).min() > 0  # the controller asked every joint for torque


def test_weak_shoulder_sags_under_gravity(sim):
    def drop(health: np.ndarray) -> float:
        sim.reset(2, 0, health)
        z0 = sim.state()[2]
        for _ in range(20):
            sim.step(np.zeros(7))  # "hold still"
        return z0 - sim.state()[2]

    assert drop(np.ones(7)) < 0.01
    assert drop(health_from_weakness(1, 0.9)) > 0.03  # gravity compensation is scaled too


def _place_target_bowl(sim: ArmSim, offset: np.ndarray) -> None:
    plate = sim.data.xpos[sim.plate_body].copy()
    address = sim.model.joint("bowl_a").qposadr[0]
    sim.data.qpos[address : address + 3] = plate + offset
    sim.data.qvel[:] = 0
    mujoco.mj_forward(sim.model, sim.data)
    for _ in range(10):
        sim.step(np.zeros(7))


def test_bowl_on_the_plate_is_success_and_beside_it_is_not(sim):
    sim.reset(2, 0, np.ones(7))
    assert not sim.success()
    _place_target_bowl(sim, np.array([0.0, 0.0, PLATE_HEIGHT + 0.002]))
    assert sim.success()
    sim.reset(2, 0, np.ones(7))
    _place_target_bowl(sim, np.array([0.0, 0.17, 0.002]))  # on the table, right beside the plate
    assert not sim.success()
    sim.reset(2, 0, np.ones(7))
    _place_target_bowl(sim, np.array([0.07, 0.0, PLATE_HEIGHT + 0.002]))  # on the plate's rim, off centre
    assert not sim.success()


def test_distractor_on_the_plate_is_not_success(sim):
    sim.reset(2, 0, np.ones(7))
    plate = sim.data.xpos[sim.plate_body].copy()
    address = sim.model.joint("bowl_b").qposadr[0]
    sim.data.qpos[address : address + 3] = plate + [0, 0, PLATE_HEIGHT + 0.002]
    mujoco.mj_forward(sim.model, sim.data)
    for _ in range(10):
        sim.step(np.zeros(7))
    assert not sim.success()


def test_torchrl_specs_and_vla_schema():
    env = DegradedArmEnv(task_id=3, image_size=64, seed=0, max_episode_steps=5)
    try:
        check_env_specs(env)
        rollout = env.rollout(3)
        validate_vla_tensordict(rollout)
        assert rollout["observation", "image", "agentview"].shape == (3, 3, 64, 64)
        assert rollout["observation", "image", "wrist"].dtype == torch.uint8
        assert rollout["observation", "state"].shape == (3, 8)
        assert rollout["observation", "health"].shape == (3, 7)
        assert rollout["observation", "joint_pos"].shape == rollout["observation", "joint_vel"].shape == (3, 7)
        assert rollout["observation", "joint_torque"].shape == (3, 7)
        assert rollout[0]["language_instruction"] == "pick up the black bowl on the cookie box and place it on the plate"
    finally:
        env.close()


def test_joint_proprioception_is_the_arm_joints_in_force():
    env = DegradedArmEnv(task_id=0, cameras=(), seed=0, max_episode_steps=20)
    try:
        tensordict = env.reset()
        np.testing.assert_array_equal(tensordict["observation", "joint_pos"].numpy(), env.sim.data.qpos[:7].astype(np.float32))
        tensordict["action"] = torch.tensor([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0])
        step = env.step(tensordict)["next"]
        np.testing.assert_array_equal(step["observation", "joint_pos"].numpy(), env.sim.data.qpos[:7].astype(np.float32))
        np.testing.assert_array_equal(step["observation", "joint_vel"].numpy(), env.sim.data.qvel[:7].astype(np.float32))
        assert step["observation", "joint_vel"].abs().max() > 0.01  # the arm moved down
        assert not torch.equal(step["observation", "joint_pos"], tensordict["observation", "joint_pos"])
    finally:
        env.close()


def test_joint_torque_is_the_command_that_health_then_scales():
    health = torch.tensor([1.0, 0.5, 1.0, 0.7, 1.0, 1.0, 1.0])
    env = DegradedArmEnv(task_id=0, cameras=(), seed=0, max_episode_steps=20, health=health.numpy())
    try:
        tensordict = env.reset()
        assert tensordict["observation", "joint_torque"].eq(0).all()  # nothing commanded yet
        tensordict["action"] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])
        commanded = env.step(tensordict)["next", "observation", "joint_torque"]
        np.testing.assert_array_equal(commanded.numpy(), env.sim.data.ctrl[:7].astype(np.float32))
        np.testing.assert_allclose(env.sim.data.actuator_force[:7], health.numpy() * env.sim.data.ctrl[:7], rtol=1e-6)
        assert commanded[1].abs() > 10  # the shoulder holds the arm up against gravity
    finally:
        env.close()


def test_image_size_256():
    env = DegradedArmEnv(task_id=0, image_size=256, cameras=("wrist",), seed=0)
    try:
        assert env.reset()["observation", "image", "wrist"].shape == (3, 256, 256)
    finally:
        env.close()


def test_reset_tensordict_picks_episode_and_health():
    env = DegradedArmEnv(cameras=(), seed=0)
    health = torch.tensor([1.0, 0.3, 1.0, 1.0, 1.0, 1.0, 1.0])
    td = env.reset(TensorDict(task_id=7, init_state_id=11, health=health))
    assert int(td["task_id"]) == 7 and int(td["init_state_id"]) == 11
    torch.testing.assert_close(td["observation", "health"], health)
    assert "stove" in td["language_instruction"]
    np.testing.assert_allclose(env.sim.model.actuator_gainprm[1, 0], 0.3)
    env.close()


def test_same_seed_same_trajectory():
    def run(seed: int) -> torch.Tensor:
        env = DegradedArmEnv(cameras=(), seed=seed)
        env.set_seed(seed)
        torch.manual_seed(seed)
        rollout = env.rollout(15)
        env.close()
        return rollout["next", "observation", "state"], rollout["task_id"]

    (states_a, task_a), (states_b, task_b) = run(3), run(3)
    torch.testing.assert_close(states_a, states_b, rtol=0, atol=0)
    assert torch.equal(task_a, task_b)


def _make_sampled_env(seed: int) -> TransformedEnv:
    return TransformedEnv(DegradedArmEnv(cameras=(), seed=seed, max_episode_steps=3), RandomHealth(seed=seed))


@pytest.mark.parametrize("batched", [SerialEnv, ParallelEnv])
def test_batched_envs(batched):
    env = batched(2, [partial(_make_sampled_env, 0), partial(_make_sampled_env, 1)])
    try:
        check_env_specs(env)
        rollout = env.rollout(4, break_when_any_done=False)
        assert rollout.shape == (2, 4)
        health = rollout["observation", "health"]
        assert (health < 1).sum(-1).eq(1).all()  # one degraded joint per episode
        assert not torch.equal(health[0, 0], health[1, 0])  # each worker draws its own
    finally:
        env.close()


@pytest.mark.parametrize(
    "sampler",
    [
        lambda: RandomHealth(num_degraded=(1, 2), weakness=(0.2, 0.9), continuous=True, seed=0),
        lambda: FixedHealth.single_joint(3, 0.5),
        lambda: FailureOnset(RandomHealth(num_degraded=1, seed=0), onset_step=1),
    ],
    ids=["random", "fixed", "onset"],
)
def test_health_samplers_fill_every_row_of_a_batched_env(sampler):
    env = TransformedEnv(DegradedArmEnv(num_envs=2, cameras=(), max_episode_steps=3), sampler())
    rollout = env.rollout(3, break_when_any_done=False)
    env.close()
    health = rollout["next", "observation", "health"]
    assert health.shape == (2, 3, 7)
    assert (health[:, -1] < 1).any(-1).all()  # every row degraded by its last step


def test_random_health_draws_per_row_and_only_for_rows_being_reset():
    env = TransformedEnv(DegradedArmEnv(num_envs=3, cameras=()), RandomHealth(weakness=(0.2, 0.9), continuous=True, seed=0))
    env.reset()
    first = [sim.health.copy() for sim in env.base_env.sims]
    env.reset(TensorDict(_reset=torch.tensor([[False], [True], [False]]), batch_size=[3]))
    again = [sim.health.copy() for sim in env.base_env.sims]
    env.close()
    assert len({tuple(health) for health in first}) == 3
    assert np.array_equal(again[0], first[0]) and np.array_equal(again[2], first[2])
    assert not np.array_equal(again[1], first[1])


def test_random_health_takes_an_int_number_of_degraded_joints():
    env = TransformedEnv(DegradedArmEnv(cameras=()), RandomHealth(num_degraded=1, seed=0))
    health = env.reset()["health"]
    env.close()
    assert int((health < 1).sum()) == 1


def _episode_reset(task_ids, init_state_ids, healths, batch_size=()) -> TensorDict:
    return TensorDict(
        task_id=torch.tensor(task_ids),
        init_state_id=torch.tensor(init_state_ids),
        health=torch.tensor(np.asarray(healths), dtype=torch.float32),
        batch_size=batch_size,
    )


def test_batched_env_matches_separate_envs():
    healths = [health_from_weakness(1, 0.5), health_from_weakness(3, 0.9)]
    batched = DegradedArmEnv(num_envs=2, cameras=("agentview",), image_size=32, render_every=2)
    singles = [DegradedArmEnv(cameras=("agentview",), image_size=32, render_every=2) for _ in range(2)]
    try:
        out = batched.reset(_episode_reset([2, 5], [0, 3], healths, batch_size=[2]))
        outs = [env.reset(_episode_reset(t, i, h)) for env, t, i, h in zip(singles, [2, 5], [0, 3], healths, strict=True)]
        actions = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (5, 2, 7)).astype(np.float32))
        for step in range(6):
            for k in range(2):
                for key in (("observation", "state"), ("observation", "health"), image_key("agentview"), "task_id"):
                    assert torch.equal(out[k][key], outs[k][key]), (step, k, key)
                assert out[k]["language_instruction"] == outs[k]["language_instruction"]
            if step == 5:
                break
            out = batched.step(out.set("action", actions[step]))["next"]
            outs = [env.step(o.set("action", actions[step, k]))["next"] for k, (env, o) in enumerate(zip(singles, outs))]
    finally:
        batched.close()
        for env in singles:
            env.close()


def test_batched_env_specs_and_partial_reset():
    env = DegradedArmEnv(num_envs=3, cameras=(), max_episode_steps=3, seed=0)
    try:
        check_env_specs(env)
        rollout = env.rollout(7, break_when_any_done=False)
        assert rollout.shape == (3, 7)
        assert rollout["next", "truncated"][:, :, 0].tolist() == [[False, False, True] * 2 + [False]] * 3
        env.rollout(2, tensordict=env.reset(), auto_reset=False)
        partial = TensorDict(_reset=torch.tensor([[False], [True], [False]]), task_id=torch.tensor([7, 7, 7]), batch_size=[3])
        out = env.reset(partial)
        assert env.elapsed_steps.tolist() == [2, 0, 2] and int(out["task_id"][1]) == 7
        assert out["language_instruction"][1] == TASKS[7].instruction
        with pytest.raises(RuntimeError, match="env.sims"):
            _ = env.sim
    finally:
        env.close()


def test_failure_onset_changes_health_mid_episode():
    after = health_from_weakness(3, 0.5)
    env = TransformedEnv(DegradedArmEnv(cameras=(), seed=0, max_episode_steps=5), FailureOnset(after, onset_step=2))
    rollout = env.rollout(10, break_when_any_done=False)
    elbow = rollout["next", "observation", "health"][:, 3].tolist()
    assert elbow == [1.0, 1.0, 0.5, 0.5, 0.5, 1.0, 1.0, 0.5, 0.5, 0.5]
    env.close()


def test_fixed_health_transform_sets_every_episode():
    env = TransformedEnv(DegradedArmEnv(cameras=(), seed=0, max_episode_steps=2), FixedHealth.single_joint(5, 0.7))
    rollout = env.rollout(6, break_when_any_done=False)
    assert torch.allclose(rollout["observation", "health"][:, 5], torch.tensor(0.3))
    env.close()


@pytest.mark.parametrize(
    "health, message",
    [
        (np.ones(6), "shape"),
        (np.r_[np.ones(6), np.nan], "finite"),
        (np.r_[np.ones(6), 1.5], "J6"),
        (np.r_[-0.1, np.ones(6)], "J0"),
    ],
)
def test_bad_health_raises(health, message):
    env = DegradedArmEnv(cameras=())
    with pytest.raises(ValueError, match=message):
        env.reset(TensorDict(health=torch.as_tensor(health, dtype=torch.float32)))
    with pytest.raises(ValueError, match=message):
        DegradedArmEnv(cameras=(), health=health)
    env.close()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_action_raises(bad):
    env = DegradedArmEnv(cameras=())
    td = env.reset()
    td["action"] = torch.tensor([0.0, bad, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        env.step(td)
    env.close()


def test_physics_blow_up_truncates_with_a_warning(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT to the working directory
    env = DegradedArmEnv(cameras=())
    td = env.reset()
    env.sim.data.qvel[:7] = 1e12
    td["action"] = torch.zeros(7)
    with pytest.warns(RuntimeWarning, match="blew up"):
        out = env.step(td)
    assert bool(out["next", "truncated"]) and bool(out["next", "done"]) and not bool(out["next", "success"])
    env.close()


def test_episode_limit_truncates():
    env = DegradedArmEnv(cameras=(), max_episode_steps=4)
    rollout = env.rollout(10)
    assert rollout.shape[0] == 4 and bool(rollout[-1]["next", "truncated"])
    env.close()


def test_shipped_init_states_are_the_versioned_ones():
    shipped = load_init_states()
    regenerated = generate_init_states(int(shipped["seed"]))
    assert INIT_STATES_PATH.name == "init_states_v1.npz"
    for key in ("fixtures", "bowls"):
        np.testing.assert_allclose(shipped[key], regenerated[key])
    assert shipped["fixtures"].shape[:2] == (10, 50)


def test_gymnasium_registration():
    env = gymnasium.make(GYM_ID, task_id=1, image_size=32)
    try:
        obs, info = env.reset(seed=0, options={"health": health_from_weakness(2, 0.5)})
        assert obs["agentview"].shape == (32, 32, 3) and obs["health"][2] == pytest.approx(0.5)
        assert env.observation_space.contains(obs) and obs["joint_pos"].shape == obs["joint_torque"].shape == (7,)
        assert "ramekin" in info["instruction"]
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not terminated and "is_success" in info
    finally:
        env.close()


def test_no_warnings_in_a_normal_episode():
    env = DegradedArmEnv(cameras=(), seed=0, max_episode_steps=30)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        env.rollout(30)
    env.close()


def test_render_every_repeats_frames_between_policy_looks():
    env = DegradedArmEnv(task_id=2, image_size=32, cameras=("wrist",), render_every=4, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0])
    frames = [td["observation", "image", "wrist"]]
    for _ in range(5):
        td = env.step(td)["next"].set("action", td["action"])
        frames.append(td["observation", "image", "wrist"])
    env.close()
    assert all(torch.equal(frames[0], frame) for frame in frames[1:4])  # steps 1-3 repeat the reset frame
    assert not torch.equal(frames[3], frames[4])  # step 4 renders afresh (the arm has moved)
    with pytest.raises(ValueError, match="render_every"):
        DegradedArmEnv(render_every=0)


def test_env_backend_choices_are_checked():
    with pytest.raises(ValueError, match="unknown env backend 'gazebo'"):
        EnvBackend("gazebo")
    with pytest.raises(ValueError, match="fast_render is a LIBERO option"):
        EnvBackend("mujoco", fast_render=True)
    with pytest.raises(ValueError, match="unknown env backend"):
        DegradedArmEnv(backend="gazebo")
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        DegradedArmEnv(num_envs=0)


def test_one_pass_cameras_equal_mujoco_renderer_per_camera():
    sim = ArmSim(SimConfig(image_size=64))
    renderer = mujoco.Renderer(sim.model, 64, 64)
    try:
        sim.reset(3, 2, np.ones(7))
        sim.step(np.r_[0.5, -0.3, 0.2, 0.0, 0.0, 0.0, 1.0])
        for camera, image in sim.images().items():
            renderer.update_scene(sim.data, camera=camera)
            assert np.array_equal(image, renderer.render().transpose(2, 0, 1)), camera
    finally:
        renderer.close()
        sim.close()


def test_rendering_works_when_torchrl_imports_mujoco_first():
    script = (
        "from torchrl.envs import InitTracker\n"
        "import hvla\n"
        "from hvla.envs import DegradedArmEnv\n"
        "env = DegradedArmEnv(image_size=32, cameras=('agentview',))\n"
        "assert env.reset()['observation', 'image', 'agentview'].max() > 0\n"
        "env.close()\n"
    )
    headless = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([sys.executable, "-c", script], env=headless, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


def test_gl_context_follows_an_explicit_mujoco_gl(monkeypatch):
    made = []

    class RecordingContext:
        def __init__(self, width: int, height: int) -> None:
            made.append((width, height))

        def make_current(self) -> None:
            pass

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setitem(sys.modules, "mujoco.osmesa", types.SimpleNamespace(GLContext=RecordingContext))
    assert isinstance(make_gl_context(64, 32), RecordingContext) and made == [(64, 32)]
