"""Shared test setup: headless MuJoCo rendering when no display is present."""
import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
