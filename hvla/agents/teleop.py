"""Mouse-and-keyboard teleoperation of the degraded arm, recorded as teleop episodes (the paper's interface).

The mouse drives the gripper's position and the keyboard its orientation, the gripper and the
session, one env step per 20 Hz frame tick. Three pieces, composed by :func:`run_teleop`:

- :class:`TeleopInput` (pure): pygame events -> one 7-D action per tick + session commands;
- :class:`TeleopSession` (no pygame): episodes on a :class:`DegradedArmEnv`, saved with an
  :class:`EpisodeWriter` as ``Source.TELEOP`` or discarded;
- :class:`TeleopWindow`: the agentview and wrist cameras side by side, a status line, the key map,
  drawn by SDL in software (MuJoCo renders the cameras offscreen; no second GL context).

Mouse mapping, in the agentview camera's frame (it faces the robot from the front): motion to the
right is +y, motion down the screen (towards the camera) is +x; with the right button held,
vertical motion drives z instead of x (up is +z). ``MOUSE_SENSITIVITY`` action units per pixel
moved within one tick, clipped to [-1, 1]: 50 px in one tick is full speed (0.05 m per step).
Rotation keys turn the gripper about world axes at ``ROTATION_SPEED`` while held.

Each saved episode moves on to the next init state; a discarded one is retried on the same one.
Quitting (Esc, closing the window) discards an unsaved episode; Ctrl-C too, and the dataset,
finalized on the way out, still opens.
"""

import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp

from hvla.data import EpisodeWriter, RecordingConfig, Source
from hvla.data.collection import EpisodeSpec
from hvla.envs import INIT_STATES_PER_TASK, ArmSim, DegradedArmEnv
from hvla.health import NUM_JOINTS, validate_health
from hvla.keys import ACTION_DIM, ACTION_KEY, CAMERAS, INSTRUCTION_KEY, image_key

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # keep the key map the first thing printed
with warnings.catch_warnings():  # pygame 2.6 imports the deprecated pkg_resources
    warnings.filterwarnings("ignore", "pkg_resources is deprecated", UserWarning)
    import pygame

#: Action units per pixel of mouse motion within one tick: 50 px per tick is full speed.
MOUSE_SENSITIVITY = 0.02
#: Rotation action while a rotation key is held: 0.3 x 0.5 rad = 0.15 rad goal offset per step.
ROTATION_SPEED = 0.3
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0
GRIPPER_KEY = pygame.K_SPACE
#: Pixels per camera view in the window (the images are scaled up to it).
VIEW_SIZE = 384
#: SDL's video drivers that show nothing: SDL falls back to them silently when no display answers.
HEADLESS_VIDEO_DRIVERS = ("offscreen", "dummy")


class NoDisplayError(RuntimeError):
    """The window would open nowhere a person can see it."""

    def __init__(self) -> None:
        super().__init__(
            "teleop found no display for its window: run it on a desktop, over `ssh -X`, or headless under a virtual "
            "X server (`xvfb-run -s '-screen 0 1280x1024x24' python recipes/teleop.py ...`, watched through a VNC "
            "viewer); set SDL_VIDEODRIVER=dummy to run it without a window on purpose"
        )


class Command(Enum):
    """A session command; the value says what it does (shown in the key map)."""

    START = "start a new episode"
    SAVE = "save the episode"
    DISCARD = "discard the episode"
    QUIT = "quit, as closing the window does (an unsaved episode is discarded)"


COMMAND_KEYS: dict[int, Command] = {
    pygame.K_n: Command.START,
    pygame.K_RETURN: Command.SAVE,
    pygame.K_BACKSPACE: Command.DISCARD,
    pygame.K_ESCAPE: Command.QUIT,
}


@dataclass(frozen=True)
class RotationKeys:
    """Two keys that turn the gripper about one world axis (action index 3, 4 or 5) while held."""

    axis: int
    positive: int
    negative: int
    meaning: str


ROTATION_KEYS: tuple[RotationKeys, ...] = (
    RotationKeys(3, pygame.K_d, pygame.K_a, "wrist roll: tilt the gripper right / left"),
    RotationKeys(4, pygame.K_w, pygame.K_s, "wrist pitch: tilt the gripper away from / towards the camera"),
    RotationKeys(5, pygame.K_e, pygame.K_q, "hand yaw: turn the gripper counter-clockwise / clockwise from above"),
)


def key_map() -> list[tuple[str, str]]:
    """The key map as (control, what it does) rows: printed on start and shown in the window."""
    return [
        ("mouse motion", "move the gripper: right = +y (right in agentview), down = +x (towards the camera)"),
        ("right button + vertical motion", "move the gripper up / down (+z / -z)"),
        *((f"{pygame.key.name(keys.positive)} / {pygame.key.name(keys.negative)}", keys.meaning) for keys in ROTATION_KEYS),
        (pygame.key.name(GRIPPER_KEY), "gripper: toggle open / closed (open at episode start)"),
        *((pygame.key.name(key), command.value) for key, command in COMMAND_KEYS.items()),
    ]


def key_map_text() -> str:
    """The key map as printed on start."""
    return "\n".join(["hvla teleop key map:", *(f"  {control:<32}{meaning}" for control, meaning in key_map())])


class TeleopInput:
    """Turns pygame events into session commands and one 7-D action per tick (no window, no env).

    Feed every event of a tick to :meth:`handle`, then take the tick's action from
    :meth:`next_action`, which sums the mouse motion since the previous call.
    """

    def __init__(self, mouse_sensitivity: float = MOUSE_SENSITIVITY, rotation_speed: float = ROTATION_SPEED):
        self.mouse_sensitivity = mouse_sensitivity
        self.rotation_speed = rotation_speed
        self.gripper_closed = False
        self._motion_pixels = np.zeros(3)
        self._held_keys: set[int] = set()

    def handle(self, event: pygame.event.Event) -> Command | None:
        """Update the input state from one event; return the session command it gives, if any."""
        if event.type == pygame.QUIT:
            return Command.QUIT
        if event.type == pygame.MOUSEMOTION:
            right, down = event.rel
            if event.buttons[pygame.BUTTON_RIGHT - 1]:
                self._motion_pixels[2] -= down
            else:
                self._motion_pixels[0] += down
            self._motion_pixels[1] += right
        elif event.type == pygame.KEYDOWN:
            if event.key in COMMAND_KEYS:
                return COMMAND_KEYS[event.key]
            if event.key == GRIPPER_KEY:
                self.gripper_closed = not self.gripper_closed
            self._held_keys.add(event.key)
        elif event.type == pygame.KEYUP:
            self._held_keys.discard(event.key)
        elif event.type == pygame.WINDOWFOCUSLOST:  # key releases elsewhere never arrive
            self._held_keys.clear()
        return None

    def next_action(self) -> torch.Tensor:
        """This tick's action: mouse motion since the last call, held rotation keys, the gripper."""
        action = torch.zeros(ACTION_DIM)
        action[:3] = torch.from_numpy(np.clip(self._motion_pixels * self.mouse_sensitivity, -1.0, 1.0))
        for keys in ROTATION_KEYS:
            direction = (keys.positive in self._held_keys) - (keys.negative in self._held_keys)
            action[keys.axis] = self.rotation_speed * direction
        action[6] = GRIPPER_CLOSE if self.gripper_closed else GRIPPER_OPEN
        self._motion_pixels[:] = 0.0
        return action

    def open_gripper(self) -> None:
        """Start the next episode with the gripper open, as the env resets it."""
        self.gripper_closed = False


class Phase(Enum):
    """Where a session is: between episodes, recording one, or holding a finished one (done)."""

    IDLE = "idle"
    RECORDING = "recording"
    ENDED = "ended (save or discard)"


class TeleopSession:
    """Teleop episodes on ``env`` at a fixed health, saved with ``writer`` or discarded (no pygame).

    Between episodes the env sits at the next episode's initial state (the scene to show);
    :meth:`start` begins recording from it and :meth:`step` advances it until the env is done.
    """

    #: Lines of :meth:`status`.
    STATUS_LINES = 3

    def __init__(self, env: DegradedArmEnv, writer: EpisodeWriter, task_id: int, init_state_id: int, health: np.ndarray):
        self.env = env
        self.writer = writer
        self.task_id = task_id
        self.init_state_id = init_state_id
        self.health = validate_health(health)
        self.phase = Phase.IDLE
        self.notice = "press n to start an episode"
        self.steps: list[TensorDictBase] = []
        self.success = False
        self._current = self._reset()

    def _reset(self) -> TensorDictBase:
        health = torch.tensor(self.health, dtype=torch.float32)
        return self.env.reset(TensorDict(task_id=self.task_id, init_state_id=self.init_state_id, health=health))

    def start(self) -> bool:
        """Begin recording from the initial state shown; False (and a notice) while an episode is open."""
        if self.phase is not Phase.IDLE:
            self.notice = "save (return) or discard (backspace) this episode first"
            return False
        self.phase = Phase.RECORDING
        self.notice = "recording: return saves, backspace discards"
        return True

    def step(self, action: torch.Tensor) -> None:
        """One env step with ``action``, recorded; does nothing unless recording."""
        if self.phase is not Phase.RECORDING:
            return
        stepped = self.env.step(self._current.set(ACTION_KEY, action))
        self.steps.append(stepped)
        self._current = step_mdp(stepped)
        self.success = self.success or bool(stepped["next", "success"])
        if bool(stepped["next", "done"]):
            self.phase = Phase.ENDED
            outcome = "success!" if self.success else "episode over (time limit or physics blow-up);"
            self.notice = f"{outcome} save (return) or discard (backspace)"

    def save(self) -> int | None:
        """Write the episode as teleop data; returns its index (None when there is nothing to save)."""
        if not self.steps:
            self.notice = "nothing to save: start an episode (n) and move first"
            return None
        spec = EpisodeSpec.make(self.task_id, self.init_state_id, self.health)
        index = self.writer.add_episode(self.steps, spec.metadata(Source.TELEOP))
        self.notice = f"saved episode {index} ({len(self.steps)} steps, success={self.success})"
        self.init_state_id = (self.init_state_id + 1) % INIT_STATES_PER_TASK
        self._end_episode()
        return index

    def discard(self) -> None:
        """Drop the episode; the next one retries the same init state."""
        if self.phase is Phase.IDLE:
            self.notice = "no episode to discard"
            return
        self.notice = f"discarded the episode ({len(self.steps)} steps)"
        self._end_episode()

    def _end_episode(self) -> None:
        self.steps = []
        self.success = False
        self.phase = Phase.IDLE
        self._current = self._reset()

    def images(self) -> dict[str, torch.Tensor]:
        """The current uint8 [3, H, W] image of each camera."""
        return {camera: self._current[image_key(camera)] for camera in CAMERAS}

    def status(self) -> list[str]:
        """Status lines: the task, then health, recording state, step count and success, then the last notice."""
        health = ",".join(f"{value:g}" for value in self.health)
        return [
            f"task {self.task_id}, init state {self.init_state_id}: {self._current[INSTRUCTION_KEY]}",
            f"health {health}   {self.phase.value}   step {len(self.steps)}/{self.env.max_episode_steps}"
            f"   success {'yes' if self.success else 'no'}",
            self.notice,
        ]


class TeleopWindow:
    """The pygame window: agentview and wrist cameras side by side, status lines, the key map.

    Opening it fails with :class:`NoDisplayError` where no display answers (unless ``SDL_VIDEODRIVER``
    asks for a headless driver).
    """

    LINE_HEIGHT = 20
    TEXT_COLOUR = (230, 230, 230)
    BACKGROUND = (25, 25, 25)

    MEANING_COLUMN = 230

    def __init__(self, key_map_rows: Sequence[tuple[str, str]], status_lines: int):
        # SDL draws the window's surface through a GL context of its own unless told otherwise; that
        # context and MuJoCo's offscreen one clash (an X error under EGL, a window stuck on its first
        # frame under GLFW). Software blits are plenty for two small camera views.
        os.environ["SDL_FRAMEBUFFER_ACCELERATION"] = "0"
        pygame.display.init()
        if pygame.display.get_driver() in HEADLESS_VIDEO_DRIVERS and "SDL_VIDEODRIVER" not in os.environ:
            pygame.display.quit()
            raise NoDisplayError
        pygame.font.init()
        self._font = pygame.font.Font(None, self.LINE_HEIGHT)
        self._key_map = list(key_map_rows)
        text_height = self.LINE_HEIGHT * (status_lines + 1 + len(self._key_map))
        self._surface = pygame.display.set_mode((VIEW_SIZE * len(CAMERAS), VIEW_SIZE + text_height))
        pygame.display.set_caption("hvla teleop")

    def draw(self, images: dict[str, torch.Tensor], status_lines: Sequence[str]) -> None:
        self._surface.fill(self.BACKGROUND)
        for column, camera in enumerate(CAMERAS):
            view = pygame.surfarray.make_surface(images[camera].permute(2, 1, 0).numpy())  # [3, H, W] -> (W, H, 3)
            self._surface.blit(pygame.transform.scale(view, (VIEW_SIZE, VIEW_SIZE)), (column * VIEW_SIZE, 0))
        rows = [(line, "") for line in status_lines] + [("", ""), *self._key_map]
        for row, (left, right) in enumerate(rows):
            y = VIEW_SIZE + 4 + row * self.LINE_HEIGHT
            self._text(left, (8, y))
            self._text(right, (self.MEANING_COLUMN, y))
        pygame.display.flip()

    def _text(self, text: str, position: tuple[int, int]) -> None:
        self._surface.blit(self._font.render(text, True, self.TEXT_COLOUR), position)

    def close(self) -> None:
        pygame.display.quit()


@dataclass(frozen=True)
class TeleopConfig:
    """What one teleop session records, and where."""

    root: Path
    task_id: int = 0
    init_state_id: int = 0
    health: np.ndarray = field(default_factory=lambda: np.ones(NUM_JOINTS))
    image_size: int = 128
    mouse_sensitivity: float = MOUSE_SENSITIVITY


def control_rate_hz(sim: ArmSim) -> int:
    """Env steps per second (20 Hz, as LIBERO): the frame rate of the window and of the dataset."""
    return round(1.0 / (sim.model.opt.timestep * sim.config.physics_steps_per_action))


def run_teleop(config: TeleopConfig, poll_events: Callable[[], Iterable[pygame.event.Event]] = pygame.event.get) -> None:
    """Open the window and teleoperate until quit; ``poll_events`` gives each tick's events."""
    with closing(TeleopWindow(key_map(), TeleopSession.STATUS_LINES)) as window:  # no display fails here, first
        print(key_map_text(), flush=True)
        with closing(DegradedArmEnv(config.task_id, image_size=config.image_size)) as env:
            rate = control_rate_hz(env.sim)
            # Every saved episode is committed at once: a person's demonstration is not played again.
            size = (config.image_size, config.image_size)
            with EpisodeWriter(RecordingConfig(config.root, fps=rate, image_size=size, commit_every=1)) as writer:
                session = TeleopSession(env, writer, config.task_id, config.init_state_id, config.health)
                controls = TeleopInput(config.mouse_sensitivity)
                clock = pygame.time.Clock()
                while _apply_commands(session, controls, poll_events()):
                    session.step(controls.next_action())  # motion while idle is dropped too
                    window.draw(session.images(), session.status())
                    clock.tick(rate)
                if session.steps:
                    print(f"quit: discarded the unsaved episode ({len(session.steps)} steps)", flush=True)
                print(f"{writer.num_episodes} episodes in {config.root}", flush=True)


def _apply_commands(session: TeleopSession, controls: TeleopInput, events: Iterable[pygame.event.Event]) -> bool:
    """Handle one tick's events in order; False once one asks to quit."""
    for event in events:
        command = controls.handle(event)
        if command is Command.QUIT:
            return False
        if command is Command.START and session.start():
            controls.open_gripper()
        elif command is Command.SAVE:
            session.save()
        elif command is Command.DISCARD:
            session.discard()
        if command is not None:
            print(session.notice, flush=True)
    return True
