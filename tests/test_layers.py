"""Imports run one way: every module imports only from its own part or from a lower layer.

The layer order is the one docs/ARCHITECTURE.md draws ("Layers"). Parts in one layer are peers
and do not import each other. Imports inside functions count as much as those at the top.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent

# From the bottom up; each layer a tuple of parts (a module or a package, by dotted name).
LAYERS = (
    ("vla_jax.numerics", "vla_jax.rig", "vla_jax.config", "vla_jax.atomic"),
    ("vla_jax.actions", "vla_jax.losses", "vla_jax.control"),
    ("vla_jax.data", "vla_jax.models"),
    ("vla_jax.sim", "vla_jax.weights"),
    ("vla_jax.train",),
    ("vla_jax.inference",),
    ("vla_jax.serve",),
    ("vla_jax.eval",),
    ("vla_jax.experiment",),
    ("configs",),
    ("experiments.registry",),
    ("experiments.run", "benchmarks"),
)
RANK = {part: rank for rank, layer in enumerate(LAYERS) for part in layer}
SOURCES = ("vla_jax", "configs", "experiments", "benchmarks")


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def part_of(module: str) -> str | None:
    """The longest entry of LAYERS that is `module` or a package holding it."""
    pieces = module.split(".")
    for n in range(len(pieces), 0, -1):
        if ".".join(pieces[:n]) in RANK:
            return ".".join(pieces[:n])
    return None


def is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def project_imports(path: pathlib.Path) -> set[str]:
    """The project modules `path` imports (`from pkg import mod` counts as pkg.mod)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                child = f"{node.module}.{alias.name}"
                names.add(child if is_module(child) else node.module)
    return {name for name in names if name.split(".")[0] in SOURCES}


def modules() -> list[pathlib.Path]:
    """Every module of the project; a root package's __init__ holds no code and is on no layer."""
    roots = {ROOT / source / "__init__.py" for source in SOURCES}
    return sorted(p for source in SOURCES for p in (ROOT / source).rglob("*.py") if p not in roots)


def climbs(source: str, target: str) -> bool:
    """Whether module `source` importing module `target` breaks the layering."""
    here, there = part_of(source), part_of(target)
    return there is None or (there != here and RANK[there] >= RANK[here])


def upward_imports() -> list[str]:
    return [f"{module_name(path)} ({part_of(module_name(path))}) imports {name} ({part_of(name)})"
            for path in modules() for name in sorted(project_imports(path)) if climbs(module_name(path), name)]


def test_every_module_is_on_a_layer():
    assert [str(p.relative_to(ROOT)) for p in modules() if part_of(module_name(p)) is None] == []


def test_no_module_imports_from_its_own_layer_or_above():
    assert upward_imports() == []


def test_layer_order_is_the_one_architecture_draws():
    """docs/ARCHITECTURE.md lists the layers top first, one line each: `N  part, part`."""
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    block = text.split("## Layers", 1)[1].split("```")[1]
    drawn = []
    for line in block.strip().splitlines():
        rank, parts = line.split(None, 1)
        drawn.append((int(rank), tuple(p.strip() for p in parts.split("  ")[0].split(","))))
    assert sorted(drawn) == list(enumerate(LAYERS))


@pytest.mark.parametrize("source, target, expected", [
    ("vla_jax.data.stats", "vla_jax.models.vla", True),  # peers in one layer
    ("vla_jax.train.step", "vla_jax.eval.offline", True),  # upward
    ("vla_jax.numerics", "vla_jax", True),  # the bare package is on no layer
    ("vla_jax.eval.offline", "vla_jax.train.step", False),  # downward
    ("vla_jax.models.vla", "vla_jax.models.vit", False),  # inside a part
    ("benchmarks.bench_infer", "benchmarks.harness", False),
])
def test_the_rule(source, target, expected):
    assert climbs(source, target) is expected


def test_imports_are_read_everywhere_in_a_file(tmp_path):
    """Top-level, function-local and `from package import module` forms all count; other
    packages' imports do not."""
    module = tmp_path / "m.py"
    module.write_text("import numpy\nfrom vla_jax.models import vla, sizes\nfrom vla_jax.eval.config import RolloutConfig\n"
                      "def f():\n    import vla_jax.train.step\n    from vla_jax import losses\n")
    assert project_imports(module) == {"vla_jax.models.vla", "vla_jax.models.sizes", "vla_jax.eval.config",
                                       "vla_jax.train.step", "vla_jax.losses"}
