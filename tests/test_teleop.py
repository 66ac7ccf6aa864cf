"""Teleoperation (hvla.agents.teleop): whole sessions driven by synthetic pygame events, headless."""

import os

os.environ["SDL_VIDEODRIVER"] = "dummy"  # headless: set before pygame opens a window

import numpy as np
import pygame
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from hvla.agents.teleop import Command, NoDisplayError, Phase, TeleopInput, TeleopSession, key_map_text, run_teleop
from hvla.configs import parse_config
from hvla.configs.teleop import TeleopRecipeConfig
from hvla.data import DEFAULT_REPO_ID, SEVERAL_JOINTS, EpisodeWriter, RecordingConfig, read_episode_metadata
from hvla.envs import ArmSim, DegradedArmEnv, SimConfig

N, SAVE, DISCARD, QUIT = pygame.K_n, pygame.K_RETURN, pygame.K_BACKSPACE, pygame.K_ESCAPE
OPEN, CLOSE = -1.0, 1.0


def parse_args(argv: list[str]):
    """The recipe's command line, as the library's session settings."""
    return parse_config(TeleopRecipeConfig, argv).session()


def press(key: int) -> pygame.event.Event:
    return pygame.event.Event(pygame.KEYDOWN, key=key)


def release(key: int) -> pygame.event.Event:
    return pygame.event.Event(pygame.KEYUP, key=key)


def motion(right: int, down: int, right_button: bool = False) -> pygame.event.Event:
    return pygame.event.Event(pygame.MOUSEMOTION, pos=(0, 0), rel=(right, down), buttons=(0, 0, int(right_button)))


class ScriptedTicks:
    """Each poll posts one tick's events to pygame's queue and reads the queue, as the window loop does."""

    def __init__(self, ticks: list[list[pygame.event.Event]], interrupt_at_end: bool = False):
        self.ticks = list(ticks)
        self.interrupt_at_end = interrupt_at_end

    def __call__(self) -> list[pygame.event.Event]:
        if not self.ticks and self.interrupt_at_end:
            raise KeyboardInterrupt  # Ctrl-C
        for event in self.ticks.pop(0):
            pygame.event.post(event)
        return pygame.event.get()


def action(y: float = 0.0, z: float = 0.0, pitch: float = 0.0, gripper: float = OPEN) -> list[float]:
    return [0.0, y, z, 0.0, pitch, 0.0, gripper]


def recorded_actions(dataset: LeRobotDataset) -> np.ndarray:
    return torch.stack(list(dataset.hf_dataset["action"])).numpy()


def test_session_saves_one_teleop_episode_with_the_inputs_as_actions(tmp_path, capsys):
    root = tmp_path / "teleop"
    ticks = [
        [press(SAVE)],  # idle: nothing to save
        [press(N)],  # recording from this tick on, one step per tick
        [motion(25, 0)],
        [motion(25, 0)],
        [motion(10, 0), motion(15, 0)],  # motion within a tick adds up
        [motion(0, -10, right_button=True)],
        [motion(0, -10, right_button=True)],
        [press(pygame.K_w)],
        [],  # w still held
        [release(pygame.K_w), press(pygame.K_SPACE)],
        [press(N)],  # refused while recording: the gripper stays closed
        [press(SAVE)],
        [press(N)],
        [motion(-30, 20)],
        [press(DISCARD)],
        [press(QUIT)],
    ]
    config = parse_args(["--root", str(root), "--task", "2", "--init_state", "5", "--joint", "3", "--weakness", "0.5"])
    run_teleop(config, poll_events=ScriptedTicks(ticks))

    printed = capsys.readouterr().out
    assert key_map_text() in printed
    assert "nothing to save" in printed and "saved episode 0 (10 steps" in printed
    assert "discarded the episode (2 steps)" in printed

    episodes = read_episode_metadata(root)
    assert len(episodes) == 1
    episode = episodes.iloc[0]
    assert (episode["source"], episode["task_id"], episode["init_state_id"]) == ("teleop", 2, 5)
    assert (episode["degraded_joint"], episode["weakness"], episode["length"]) == (3, 0.5, 10)
    np.testing.assert_array_equal(episode["init_health"], [1, 1, 1, 0.5, 1, 1, 1])

    dataset = LeRobotDataset(DEFAULT_REPO_ID, root=root)
    assert (dataset.num_episodes, len(dataset)) == (1, 10)
    expected = [action(), *[action(y=0.5)] * 3, *[action(z=0.2)] * 2, *[action(pitch=0.3)] * 2]
    expected += [action(gripper=CLOSE)] * 2
    np.testing.assert_allclose(recorded_actions(dataset), expected, atol=1e-6)
    states = torch.stack(list(dataset.hf_dataset["observation.state"])).numpy()
    assert states[4, 1] - states[1, 1] > 0.01  # the rightward motion moved the gripper towards +y
    health = torch.stack(list(dataset.hf_dataset["observation.health"])).numpy()
    np.testing.assert_array_equal(health, np.tile([1, 1, 1, 0.5, 1, 1, 1], (10, 1)))
    assert dataset[9]["observation.images.agentview"].shape == (3, 128, 128)


def test_interrupted_session_keeps_saved_episodes_and_moves_on_through_init_states(tmp_path):
    root = tmp_path / "teleop"
    episode = [[press(N)], [motion(50, 0)], [press(SAVE)]]
    config = parse_args(["--root", str(root), "--init_state", "49", "--health", "[1, 1, 0.7, 1, 1, 0.3, 1]"])
    with pytest.raises(KeyboardInterrupt):
        run_teleop(config, poll_events=ScriptedTicks([*episode, *episode, [press(N)], [motion(5, 5)]], True))

    episodes = read_episode_metadata(root)
    assert episodes["init_state_id"].tolist() == [49, 0]  # wraps around after the last init state
    assert episodes["degraded_joint"].tolist() == [SEVERAL_JOINTS] * 2
    np.testing.assert_allclose(episodes["weakness"], [0.7, 0.7], rtol=1e-6)
    dataset = LeRobotDataset(DEFAULT_REPO_ID, root=root)
    assert (dataset.num_episodes, len(dataset)) == (2, 4)
    np.testing.assert_allclose(recorded_actions(dataset)[:, 1], [0.0, 1.0, 0.0, 1.0])  # 50 px in a tick: full speed


def test_without_a_display_teleop_fails_before_any_work(tmp_path, monkeypatch):
    """SDL falls back to an invisible window when no display answers; teleop says so instead of recording blind."""
    for variable in ("SDL_VIDEODRIVER", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(variable, raising=False)
    root = tmp_path / "teleop"
    with pytest.raises(NoDisplayError, match="no display.*xvfb-run"):
        run_teleop(parse_args(["--root", str(root)]), poll_events=ScriptedTicks([[press(QUIT)]]))
    assert not root.exists()


def test_an_episode_that_ends_waits_for_save_or_discard(tmp_path):
    env = DegradedArmEnv(0, image_size=32, max_episode_steps=3)
    with EpisodeWriter(RecordingConfig(tmp_path / "teleop", image_size=(32, 32))) as writer:
        session = TeleopSession(env, writer, task_id=0, init_state_id=0, health=np.ones(7))
        assert session.start()
        for _ in range(5):
            session.step(torch.tensor(action(y=0.5)))
        assert (session.phase, len(session.steps)) == (Phase.ENDED, 3)
        assert "episode over" in session.notice and not session.start()
        session.discard()
        assert (session.phase, session.init_state_id, writer.num_episodes) == (Phase.IDLE, 0, 0)
    env.close()


def test_mouse_maps_to_the_agentview_frame():
    """Rightward mouse motion is +y and downward +x: the agentview camera's right and down, in world axes."""
    controls = TeleopInput()
    controls.handle(motion(20, 30))
    np.testing.assert_allclose(controls.next_action()[:3], [0.6, 0.4, 0.0])
    sim = ArmSim(SimConfig(cameras=()))
    sim.reset(0, 0, np.ones(7))
    camera_right, camera_up = sim.data.cam_xmat[sim.model.camera("agentview").id].reshape(3, 3).T[:2]
    np.testing.assert_allclose(camera_right, [0, 1, 0], atol=1e-9)
    assert camera_up[0] < -0.5  # down on the screen is towards the camera, +x
    sim.close()


def test_input_clips_motion_and_holds_keys_until_released_or_focus_lost():
    controls = TeleopInput(mouse_sensitivity=0.02, rotation_speed=0.3)
    controls.handle(motion(200, 0))
    controls.handle(motion(0, 70, right_button=True))
    assert controls.next_action()[:3].tolist() == [0.0, 1.0, -1.0]
    assert controls.next_action()[:3].tolist() == [0.0, 0.0, 0.0]  # motion counts once
    for key in (pygame.K_d, pygame.K_s, pygame.K_e, pygame.K_q):
        controls.handle(press(key))
    np.testing.assert_allclose(controls.next_action()[3:6], [0.3, -0.3, 0.0])  # e and q cancel
    controls.handle(pygame.event.Event(pygame.WINDOWFOCUSLOST))
    assert controls.next_action()[3:6].tolist() == [0.0, 0.0, 0.0]
    controls.handle(press(pygame.K_SPACE))
    assert controls.next_action()[6] == CLOSE
    controls.handle(press(pygame.K_SPACE))
    assert controls.next_action()[6] == OPEN
    assert controls.handle(press(N)) is Command.START
    assert controls.handle(pygame.event.Event(pygame.QUIT)) is Command.QUIT  # closing the window


@pytest.mark.parametrize(
    ("health", "message"),
    [
        ("[1, 0.5, 1]", r"shape \(7,\)"),
        ("[1, 1, 1, 1, 1, 1, 1.5]", r"must lie in \[0, 1\].*J6"),
        ("[1, -0.2, 1, 1, 1, 1, 1]", r"must lie in \[0, 1\].*J1"),
    ],
)
def test_bad_health_is_an_error_naming_the_problem(health, message):
    with pytest.raises(SystemExit, match=message):
        parse_args(["--root", "data", "--health", health])


def test_health_is_given_one_way():
    config = parse_args(["--root", "data", "--joint", "1", "--weakness", "0.3"])
    assert config.health.tolist() == [1, 0.7, 1, 1, 1, 1, 1]
    for argv in (["--joint", "1"], ["--health", "1,1,1,1,1,1,1", "--joint", "1", "--weakness", "0.3"]):
        with pytest.raises(SystemExit):
            parse_args(["--root", "data", *argv])
