"""MuJoCo stand-in for the cell: arm, wrist RGB-D camera, table, parts, and the data tiers."""
import os as _os

# Headless rendering: MuJoCo picks its OpenGL backend at import, so this must run before any
# `import mujoco` in this package. A user with a display keeps their own choice.
if not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")
