"""The scripted expert: solves the healthy tasks, and its health-aware plan beats the blind one."""

import numpy as np
import pytest

from hvla.envs import DegradedArmEnv
from hvla.envs.sim import ArmSim, SimConfig
from hvla.expert import ExpertConfig, ExpertPolicy, ScriptedExpert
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
