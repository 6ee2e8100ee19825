"""Test-session setup that must happen before JAX is imported anywhere, and the worker count.

Multi-device tests (data-parallel equivalence) need several devices; on the CPU we get them
from XLA's fake host devices. Setting the flag here, before any test module imports JAX,
gives every test process four CPU devices; single-device code is unaffected.
"""

import os
import shutil
import tempfile

_FLAG = "--xla_force_host_platform_device_count=4"
if _FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# One persistent compilation cache for the whole session, shared by the xdist workers (they
# inherit the controller's environment): the tiny model's programs recur across test modules,
# and compiling them is most of the suite's time on the CPU. A cache entry is keyed by the
# program, its compile options and the jax version, so a hit is the program a miss would build.
_CACHE = "JAX_COMPILATION_CACHE_DIR"
_OWN_CACHE = _CACHE not in os.environ
if _OWN_CACHE:
    os.environ[_CACHE] = tempfile.mkdtemp(prefix="vla_jax_test_jit_")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the controller made it; it removes it
        shutil.rmtree(os.environ[_CACHE], ignore_errors=True)


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one worker per core, at most 4. Each worker holds its own
    JAX, MuJoCo and torch (2-4 GiB); test modules stay whole on one worker (``--dist loadscope``),
    so module fixtures are built once."""
    return min(os.cpu_count() or 1, 4)
