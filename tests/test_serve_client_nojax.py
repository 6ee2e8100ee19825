"""The robot-side modules import without JAX (a robot computer has numpy, websockets, msgpack)."""

import subprocess
import sys

import pytest

ROBOT_SIDE = ["vla_jax.serve.client", "vla_jax.serve.protocol", "vla_jax.control.planner", "vla_jax.control.chunking"]


@pytest.mark.parametrize("module", ROBOT_SIDE)
def test_robot_side_module_does_not_import_jax(module):
    code = (
        "import sys, importlib; importlib.import_module(sys.argv[1]); "
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax', 'optax', 'orbax', 'tensorflow', 'torch')); "
        "assert not heavy, heavy"
    )
    result = subprocess.run([sys.executable, "-c", code, module], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
