"""Test-wide setup: MuJoCo renders offscreen through EGL (set before anything imports mujoco)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
