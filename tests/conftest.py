"""Test-wide settings: nothing may reach a model hub; rendering is headless."""

import os

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")
