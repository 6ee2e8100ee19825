"""Test-session setup that must happen before JAX is imported anywhere.

Multi-device tests (data-parallel equivalence) need several devices; on the CPU we get them
from XLA's fake host devices. Setting the flag here, before any test module imports JAX,
gives every test process four CPU devices; single-device code is unaffected.
"""

import os

_FLAG = "--xla_force_host_platform_device_count=4"
if _FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
