"""The scripted expert: solves the healthy tasks, and its health-aware plan beats the blind one."""

import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest

from hvla.agents.expert import ExpertConfig, ExpertPolicy, ScriptedExpert, expert_version
from hvla.agents.planner import Waypoint
from hvla.envs import DegradedArmEnv
from hvla.envs.sim import DISTRACTOR_BOWL, POSITION_SCALE, ArmSim, GraspGeometry, SimConfig
from hvla.health import health_from_weakness


def run_episode(task_id: int, init_state_id: int, health: np.ndarray, health_aware: bool = True) -> bool:
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(task_id, init_state_id, health)
    expert = ScriptedExpert(sim, ExpertConfig(health_aware=health_aware))
    expert.reset()
    for _ in range(220):
        if not sim.step(expert.act()):
            return False
        if sim.success():
            return True
    return False


@pytest.mark.parametrize("task_id", range(10))
def test_expert_solves_every_healthy_task(task_id):
    assert run_episode(task_id, init_state_id=task_id % 3, health=np.ones(7))


def test_health_aware_plan_beats_the_blind_one_with_a_stiff_wrist():
    health = health_from_weakness(5, 0.9)  # wrist pitch nearly locked
    assert run_episode(3, 0, health, health_aware=True)
    assert not run_episode(3, 0, health, health_aware=False)


def test_expert_policy_replans_after_every_reset():
    env = DegradedArmEnv(task_id=2, cameras=(), seed=0)
    rollout = env.rollout(220, ExpertPolicy(env), break_when_any_done=False)
    assert int(rollout["next", "success"].sum()) >= 3  # three episodes solved back to back
    env.close()


def idle_steps_before_grasp(config: ExpertConfig) -> tuple[int, bool]:
    """Steps the TCP stands still (< 0.5 mm) with the gripper open, and whether the episode succeeds."""
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 30, health_from_weakness(1, 0.3))  # a weak shoulder sags below the grasp point
    expert = ScriptedExpert(sim, config)
    expert.reset()
    idle, previous = 0, sim.data.site_xpos[sim.tcp_site].copy()
    for _ in range(220):
        action = expert.act()
        if not sim.step(action) or sim.success():
            break
        position = sim.data.site_xpos[sim.tcp_site].copy()
        if action[6] < 0 and np.linalg.norm(position - previous) < 0.0005:
            idle += 1
        previous = position
    return idle, sim.success()


def test_expert_moves_on_when_a_weak_joint_stalls_it():
    idle, success = idle_steps_before_grasp(ExpertConfig())
    idle_waiting, success_waiting = idle_steps_before_grasp(ExpertConfig(stall_window=None))
    assert success and success_waiting
    assert idle_waiting >= 15  # without the stall rule it waits out the grasp waypoint's limit
    assert idle <= ExpertConfig().stall_window + 1


def actions_of_episode(task_id: int, init_state_id: int, health: np.ndarray, config: ExpertConfig) -> np.ndarray:
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(task_id, init_state_id, health)
    expert = ScriptedExpert(sim, config)
    expert.reset()
    actions = []
    for _ in range(220):
        actions.append(expert.act())
        if not sim.step(actions[-1]) or sim.success():
            break
    return np.stack(actions)


@pytest.mark.parametrize("task_id", range(10))
def test_stall_rotation_gain_and_rehearsal_rules_leave_healthy_demonstrations_unchanged(task_id):
    """The base is trained on healthy demonstrations recorded before the rules existed."""
    init_state_id = 40 + task_id
    with_rules = actions_of_episode(task_id, init_state_id, np.ones(7), ExpertConfig())
    without = actions_of_episode(
        task_id, init_state_id, np.ones(7), ExpertConfig(stall_window=None, rotation_gain_joints=(), rehearse_preferred_plan=False)
    )
    np.testing.assert_array_equal(with_rules, without)


def test_a_weak_wrist_turns_the_hand_gently_instead_of_saturating():
    health = health_from_weakness(5, 0.9)
    fixed = actions_of_episode(2, 30, health, ExpertConfig(rotation_gain_joints=()))
    scaled = actions_of_episode(2, 30, health, ExpertConfig())
    assert (np.abs(fixed[:, 3:6]).max(-1) >= 1).mean() > 0.5  # the full gain saturates most steps ...
    assert np.abs(scaled[:, 3:6]).max() < 1 and len(scaled) < len(fixed) == 220  # ... and fails; 0.1 x the gain succeeds
    blind = actions_of_episode(2, 30, health, ExpertConfig(health_aware=False))
    assert (np.abs(blind[:, 3:6]).max(-1) >= 1).mean() > 0.5  # the health-blind expert cannot know


def test_rehearsal_keeps_the_preferred_grasp_and_leaves_the_simulation_as_it_was():
    """J5 at w=0.9: the checks reject the nominal grasp, its rehearsal succeeds, so the expert keeps it."""
    health = health_from_weakness(5, 0.9)
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(3, 30, health)
    before = sim.data.qpos.copy(), sim.data.qvel.copy(), sim.data.time
    expert = ScriptedExpert(sim)
    expert.reset()
    np.testing.assert_array_equal(sim.data.qpos, before[0])
    np.testing.assert_array_equal(sim.data.qvel, before[1])
    assert sim.data.time == before[2]
    assert expert.plan == expert.planner.candidates()[0]
    checks_only = ScriptedExpert(sim, ExpertConfig(rehearse_preferred_plan=False))
    checks_only.reset()
    assert checks_only.plan.rim_angle != expert.plan.rim_angle and checks_only.plan.tilt == pytest.approx(np.deg2rad(45))
    # The episode replays its rehearsal: the same physics from the same state.
    assert run_episode(3, 30, health)


def test_expert_version_names_the_code(tmp_path, monkeypatch):
    """A rule changed in the planner's code, not in ``ExpertConfig``, is a new expert too: its caches are not reused."""
    import hvla.agents.planner as planner

    before = expert_version()
    edited = tmp_path / "planner.py"
    edited.write_text(Path(planner.__file__).read_text().replace("COLLISION_DEPTH = 0.003", "COLLISION_DEPTH = 0.004"))
    monkeypatch.setattr(planner, "__file__", str(edited))
    assert expert_version() != before


def test_expert_version_names_the_configuration():
    assert expert_version() == expert_version(ExpertConfig())
    assert len({expert_version(), expert_version(ExpertConfig(stall_window=None)), expert_version(ExpertConfig(rotation_gain_joints=())),
                expert_version(ExpertConfig(rehearse_preferred_plan=False))}) == 4


def test_the_planner_sees_what_blocks_a_path():
    """The nominal path is free in the scene as it is, and blocked with the other bowl where its outer finger descends."""
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    expert = ScriptedExpert(sim)
    expert.reset()
    planner, nominal = expert.planner, expert.planner.candidates()[0]
    assert expert.plan == nominal and expert.plan_feasible
    waypoints = planner._waypoints_for(nominal)
    _, postures = planner._solve_path(waypoints, sim.joint_ranges(np.ones(7)), give_up=1.0)
    path = planner._joint_path(waypoints, postures)
    bowl_offset = sim.data.xpos[sim.target_body] - waypoints[1].position
    assert not planner._collides(path, waypoints[1].rotation, bowl_offset)
    beside = sim.data.xpos[sim.target_body] + 0.16 * np.array([np.cos(nominal.rim_angle), np.sin(nominal.rim_angle), 0.0])
    address = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.model.body(DISTRACTOR_BOWL).id]]
    sim.data.qpos[address : address + 3] = beside
    mujoco.mj_forward(sim.model, sim.data)
    assert planner._collides(path, waypoints[1].rotation, bowl_offset)


def _nominal_path(sim: ArmSim):
    expert = ScriptedExpert(sim)
    expert.reset()
    planner, nominal = expert.planner, expert.planner.candidates()[0]
    waypoints = planner._waypoints_for(nominal)
    _, postures = planner._solve_path(waypoints, sim.joint_ranges(np.ones(7)), give_up=1.0)
    bowl_offset = sim.data.xpos[sim.target_body] - waypoints[1].position
    return planner, waypoints, planner._joint_path(waypoints, postures), bowl_offset


def _move_body(sim: ArmSim, body: int, shift: np.ndarray) -> None:
    address = sim.model.jnt_qposadr[sim.model.body_jntadr[body]]
    sim.data.qpos[address : address + 3] += shift
    mujoco.mj_forward(sim.model, sim.data)


def test_the_planner_checks_the_move_into_the_plan():
    """The other bowl on the straight line from the start to the first waypoint blocks the plan, not only its own segments."""
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    sim.data.qpos[0] += 0.6  # the arm starts turned away: a long move into the plan
    mujoco.mj_forward(sim.model, sim.data)
    planner, waypoints, path, bowl_offset = _nominal_path(sim)
    move = planner._move_into_plan(waypoints[0], sim.joint_ranges(np.ones(7)))
    assert not planner._collides(move + path, waypoints[1].rotation, bowl_offset)
    start, distractor = sim.data.site_xpos[sim.tcp_site].copy(), sim.model.body(DISTRACTOR_BOWL).id
    on_the_way = start + 0.3 * (waypoints[0].position - start) - np.array([0.0, 0.0, sim.grasp.bowl_height / 2])
    _move_body(sim, distractor, on_the_way - sim.data.xpos[distractor])
    assert not planner._collides(path, waypoints[1].rotation, bowl_offset)
    assert planner._collides(move + path, waypoints[1].rotation, bowl_offset)


def test_the_hand_landing_on_the_bowl_blocks_the_plan():
    """The fingers may touch the bowl they grasp; the palm on its rim (the bowl standing higher than planned) may not."""
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    planner, waypoints, path, bowl_offset = _nominal_path(sim)
    _move_body(sim, sim.target_body, np.array([0.0, 0.0, 0.05]))
    assert planner._collides(path, waypoints[1].rotation, bowl_offset)
    planner._finger_bodies = planner._arm_bodies  # the whole hand taken for fingers: nothing is blocked
    assert not planner._collides(path, waypoints[1].rotation, bowl_offset)


def test_a_tilted_bowl_measures_as_an_upright_one():
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    upright = GraspGeometry.measure(sim.model, sim.data, sim.target_body, sim.plate_body)
    address = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.target_body]]
    sim.data.qpos[address + 3 : address + 7] = [np.cos(0.15), np.sin(0.15), 0.0, 0.0]  # 17 degrees about x
    mujoco.mj_forward(sim.model, sim.data)
    tilted = GraspGeometry.measure(sim.model, sim.data, sim.target_body, sim.plate_body)
    assert tilted.bowl_height == pytest.approx(upright.bowl_height, abs=1e-6)
    assert tilted.bowl_rim_radius == pytest.approx(upright.bowl_rim_radius, abs=1e-6)


def test_while_carrying_the_expert_aims_the_bowl_not_the_hand():
    """A bowl 2 cm off its planned place in the hand shifts the carry target by the 1 cm beyond the dead band."""
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    expert = ScriptedExpert(sim)
    expert.reset()
    bowl_offset = sim.data.xpos[sim.target_body] - sim.data.site_xpos[sim.tcp_site]
    here = Waypoint(sim.data.site_xpos[sim.tcp_site].copy(), sim.data.site_xmat[sim.tcp_site].reshape(3, 3).copy(), 1.0)
    for offset_error, expected in ((0.02, 0.01), (0.005, 0.0), (0.08, 0.0)):  # beyond the dead band, inside it, not in the hand
        expert.follow([dataclasses.replace(here, carrying=True)], bowl_offset - [offset_error, 0, 0])
        action = expert.act()
        assert action[0] * POSITION_SCALE / expert.config.position_gain == pytest.approx(-expected, abs=1e-9)


def solves_with_the_bowl_moved(shift: np.ndarray, config: ExpertConfig) -> bool:
    """Task 0 with the bowl moved by ``shift`` (m) after the plan was made, before the first action."""
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    expert = ScriptedExpert(sim, config)
    expert.reset()
    address = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.target_body]]
    sim.data.qpos[address : address + 3] += shift
    mujoco.mj_forward(sim.model, sim.data)
    for _ in range(220):
        if not sim.step(expert.act()) or sim.success():
            break
    return sim.success()


def test_the_expert_plans_again_for_a_bowl_that_moved_on_its_own():
    """3 cm away from the side the fingers come from: the first plan misses the rim, the second one grasps it."""
    away = np.array([0.0, 0.03, 0.0])
    assert solves_with_the_bowl_moved(away, ExpertConfig())
    assert not solves_with_the_bowl_moved(away, ExpertConfig(replan_after_bowl_moves=None))


def test_the_expert_does_not_plan_for_a_bowl_in_flight():
    """Task 1's init state 0 pops its bowl 3 cm off the table in the first steps, and it lands back where it was:
    planned for while in the air, the grasp would close above the rim."""
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(1, 0, np.ones(7))
    expert = ScriptedExpert(sim)
    expert.reset()
    heights = []
    for _ in range(220):
        if not sim.step(expert.act()) or sim.success():
            break
        heights.append(sim.data.xpos[sim.target_body][2])
    assert max(heights[:15]) > 0.02  # the hop this test is about
    assert sim.success()
