"""vla_jax: dexterous collaborative vision-language-action models in JAX."""

import os

# MuJoCo picks its OpenGL backend when it is first imported, and several modules import it: set
# headless offscreen rendering (EGL) here, before any of them, unless the user chose a backend.
os.environ.setdefault("MUJOCO_GL", "egl")
