"""Teleop in a real X window: the recipe under Xvfb, driven by synthetic X input (xdotool, XTEST).

Screenshots are read from Xvfb's framebuffer file (``-fbdir``, XWD format): what the X server shows,
not what the app thinks it drew.
"""

import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from hvla.agents.teleop import GRIPPER_CLOSE, GRIPPER_OPEN, MOUSE_SENSITIVITY, VIEW_SIZE, TeleopSession, TeleopWindow
from hvla.data import DEFAULT_REPO_ID, read_episode_metadata

pytestmark = pytest.mark.skipif(
    shutil.which("Xvfb") is None or shutil.which("xdotool") is None,
    reason="needs an X server to run in and synthetic input: apt-get install xvfb xdotool",
)

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "teleop.py"
SCREEN = (1024, 768)
#: Pixels per mouse move: even the moves of a second landing in one tick stay under full speed (unclipped).
MOVE = 5
RIGHT_MOVES, UP_MOVES = 20, 8
STATUS_ROWS = slice(VIEW_SIZE, VIEW_SIZE + TeleopWindow.LINE_HEIGHT * TeleopSession.STATUS_LINES)


class Xvfb:
    """An Xvfb server on a free display whose screen is readable as a file."""

    def __init__(self, directory: Path):
        read_end, write_end = os.pipe()
        self._process = subprocess.Popen(
            ["Xvfb", "-displayfd", str(write_end), "-screen", "0", f"{SCREEN[0]}x{SCREEN[1]}x24",
             "-fbdir", str(directory), "-nolisten", "tcp"],
            pass_fds=(write_end,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        os.close(write_end)
        with os.fdopen(read_end) as display_number:
            number = display_number.readline().strip()  # written once the server accepts clients
        assert number, f"Xvfb did not start (exit code {self._process.wait(timeout=10)})"
        self.display = f":{number}"
        self._framebuffer = directory / "Xvfb_screen0"

    def run(self, *args: str) -> str:
        """One X client command on this display (bounded in time); its stdout."""
        environment = {**os.environ, "DISPLAY": self.display}
        return subprocess.run(args, env=environment, capture_output=True, text=True, timeout=20, check=True).stdout

    def windows(self, pid: int) -> list[str]:
        """The ids of the mapped windows of process ``pid``."""
        environment = {**os.environ, "DISPLAY": self.display}
        command = ["xdotool", "search", "--onlyvisible", "--pid", str(pid)]
        return subprocess.run(command, env=environment, capture_output=True, text=True, timeout=20).stdout.split()

    def screenshot(self) -> np.ndarray:
        """The whole screen, uint8 (height, width, 3) RGB, from the XWD framebuffer file."""
        data = self._framebuffer.read_bytes()
        header = np.frombuffer(data, ">u4", 25)
        header_size, width, height, byte_order, bits_per_pixel, bytes_per_line, colours = (
            int(header[i]) for i in (0, 4, 5, 7, 11, 12, 19)
        )
        assert (byte_order, bits_per_pixel) == (0, 32), "expected a little-endian 32-bit screen"
        offset = header_size + 12 * colours
        pixels = np.frombuffer(data, np.uint8, height * bytes_per_line, offset).reshape(height, bytes_per_line)
        return pixels[:, : 4 * width].reshape(height, width, 4)[:, :, 2::-1]  # little-endian BGRX -> RGB

    def close(self) -> None:
        self._process.terminate()
        try:
            self._process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()


class Recipe:
    """``recipes/teleop.py`` on the display, its printed lines collected as they come."""

    def __init__(self, display: str, argv: list[str]):
        environment = {**os.environ, "DISPLAY": display, "OMP_NUM_THREADS": "1"}
        environment.pop("SDL_VIDEODRIVER", None)  # the real X11 window, not a dummy one
        self.process = subprocess.Popen(
            [sys.executable, str(RECIPE), *argv], env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.printed: list[str] = []
        self._matched = 0
        self._reader = threading.Thread(target=lambda: self.printed.extend(self.process.stdout), daemon=True)
        self._reader.start()

    def check_running(self) -> None:
        if self.process.poll() is not None:
            self._reader.join(timeout=10)
            raise AssertionError(f"teleop exited ({self.process.returncode}):\n{''.join(self.printed)}")

    def wait_for(self, text: str, timeout: float = 60) -> str:
        """The first line printed after the previous match that contains ``text``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for index in range(self._matched, len(self.printed)):
                if text in self.printed[index]:
                    self._matched = index + 1
                    return self.printed[index]
            self.check_running()
            time.sleep(0.1)
        raise AssertionError(f"teleop never printed {text!r}:\n{''.join(self.printed)}")

    def wait_for_window(self, xvfb: Xvfb, timeout: float = 120) -> str:
        """The id of the app's window once it is mapped."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if windows := xvfb.windows(self.process.pid):
                return windows[0]
            self.check_running()
            time.sleep(0.5)
        raise AssertionError(f"no teleop window after {timeout} s:\n{''.join(self.printed)}")

    def exit_code(self, timeout: float = 60) -> int:
        """Wait for the app to exit; all it printed is in ``printed`` then."""
        code = self.process.wait(timeout=timeout)
        self._reader.join(timeout=10)
        return code

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


@pytest.fixture
def xvfb(tmp_path):
    framebuffer = tmp_path / "framebuffer"
    framebuffer.mkdir()
    server = Xvfb(framebuffer)
    yield server
    server.close()


def on_screen(xvfb: Xvfb, window: str) -> Callable[[], np.ndarray]:
    """A function that takes a screenshot of ``window`` (int, to take differences)."""
    geometry = dict(line.split("=") for line in xvfb.run("xdotool", "getwindowgeometry", "--shell", window).split())
    left, top, width, height = (int(geometry[name]) for name in ("X", "Y", "WIDTH", "HEIGHT"))
    return lambda: xvfb.screenshot()[top : top + height, left : left + width].astype(int)


def settled(screenshot: Callable[[], np.ndarray]) -> np.ndarray:
    """The window once two screenshots agree (between episodes it draws the same frame each tick)."""
    previous = screenshot()
    for _ in range(100):
        time.sleep(0.2)
        current = screenshot()
        if np.array_equal(current, previous) and current.std() > 0:
            return current
        previous = current
    raise AssertionError("the window never settled")


def changed(before: np.ndarray, after: np.ndarray, rows: slice) -> float:
    """The share of pixels in ``rows`` of the window that differ."""
    return float(np.mean(np.abs(before[rows] - after[rows]).max(axis=-1) > 0))


def test_a_person_records_an_episode_in_the_real_window(xvfb, tmp_path):
    root = tmp_path / "teleop"
    app = Recipe(xvfb.display, ["--root", str(root), "--joint", "3", "--weakness", "0.5", "--image_size", "64"])
    try:
        window = app.wait_for_window(xvfb)
        screenshot = on_screen(xvfb, window)
        xvfb.run("xdotool", "windowfocus", window, "mousemove", "--window", window, str(VIEW_SIZE // 2), str(VIEW_SIZE // 2))
        idle = settled(screenshot)

        xvfb.run("xdotool", "key", "n")
        app.wait_for("recording")
        for _ in range(RIGHT_MOVES):  # +y
            xvfb.run("xdotool", "mousemove_relative", "--", str(MOVE), "0")
            time.sleep(0.1)
        moved = screenshot()
        xvfb.run("xdotool", "mousedown", "3")
        for _ in range(UP_MOVES):  # with the right button held: +z
            xvfb.run("xdotool", "mousemove_relative", "--", "0", str(-MOVE))
            time.sleep(0.1)
        xvfb.run("xdotool", "mouseup", "3", "key", "space")  # grasp
        time.sleep(0.5)
        grasped = screenshot()
        xvfb.run("xdotool", "key", "Return")
        steps = int(app.wait_for("saved episode 0").split("(")[1].split()[0])
        next_episode = settled(screenshot)

        xvfb.run("xdotool", "key", "Escape")
        assert app.exit_code() == 0, "".join(app.printed)
        assert "1 episodes in" in app.printed[-1]
        assert not xvfb.windows(app.process.pid), "the window outlived the app"
    finally:
        app.stop()

    views = slice(0, VIEW_SIZE)
    assert changed(idle, moved, views) > 0.01, "the cameras did not follow the arm"
    assert changed(moved, grasped, views) > 0.01, "the view froze while recording"
    assert changed(idle, moved, STATUS_ROWS) > 0 and changed(moved, grasped, STATUS_ROWS) > 0, "the status froze"
    assert changed(grasped, next_episode, views) > 0.01, "the next episode's scene is not shown"
    assert changed(grasped, next_episode, STATUS_ROWS) > 0

    (episode,) = read_episode_metadata(root).itertuples()
    assert (episode.source, episode.degraded_joint, episode.weakness, episode.length) == ("teleop", 3, 0.5, steps)
    actions = torch.stack(list(LeRobotDataset(DEFAULT_REPO_ID, root=root).hf_dataset["action"])).numpy()
    assert actions.shape == (steps, 7)
    moved_pixels = [0, RIGHT_MOVES * MOVE, UP_MOVES * MOVE]
    np.testing.assert_allclose(actions[:, :3].sum(axis=0), np.multiply(moved_pixels, MOUSE_SENSITIVITY), atol=1e-5)
    assert actions[0, 6] == GRIPPER_OPEN and actions[-1, 6] == GRIPPER_CLOSE
