"""Dotted overrides, sweeps and the registry: type checks and closest-match messages."""

import dataclasses
from typing import Literal

import pytest

from vla_jax.config.overrides import (
    ConfigError, apply_overrides, describe_keys, expand_sweep, cli_value, from_dict, get_path, key_table,
    parse_assignments, to_dict,
)
from vla_jax.actions.proprio import ProprioNorm
from vla_jax.config.registry import Registry


@dataclasses.dataclass(frozen=True)
class Optim:
    lr: float = 3e-4
    clip: float | None = 1.0
    schedule: Literal["constant", "cosine"] = "constant"


@dataclasses.dataclass(frozen=True)
class Cfg:
    steps: int = 10
    film: bool = False
    cameras: tuple[str, ...] = ("front",)
    optim: Optim = Optim()


def test_typed_values_from_strings():
    cfg = apply_overrides(Cfg(), {
        "steps": "20", "film": "true", "cameras": "front,top", "optim.lr": "1e-4",
        "optim.clip": "none", "optim.schedule": "cosine",
    })
    assert cfg == Cfg(20, True, ("front", "top"), Optim(1e-4, None, "cosine"))
    assert Cfg().steps == 10  # frozen: the original is unchanged


def test_python_values_pass_through_checked():
    assert apply_overrides(Cfg(), {"optim.lr": 1, "cameras": ("a", "b")}).optim.lr == 1.0
    with pytest.raises(ConfigError, match="'film': 3 is not a valid bool"):
        apply_overrides(Cfg(), {"film": 3})


@pytest.mark.parametrize("key, value, message", [
    ("steps", "ten", "config key 'steps': 'ten' is not a valid int"),
    ("steps", "1.5", "is not a valid int"),
    ("film", "maybe", "'maybe' is not a valid bool"),
    ("optim.schedule", "cosin", "is not a valid Literal"),
    ("optim.lr", "fast", "'optim.lr': 'fast' is not a valid float"),
])
def test_bad_values_name_key_and_type(key, value, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(Cfg(), {key: value})


def test_unknown_keys_get_closest_match():
    with pytest.raises(ConfigError, match=r"unknown config key 'optim.lrr'.*did you mean 'optim.lr'"):
        apply_overrides(Cfg(), {"optim.lrr": "1"})
    with pytest.raises(ConfigError, match=r"did you mean 'steps'"):
        apply_overrides(Cfg(), {"stepz": "1"})
    with pytest.raises(ConfigError, match="'steps' is a int, not a config section"):
        apply_overrides(Cfg(), {"steps.x": "1"})
    with pytest.raises(ConfigError, match="not of the form"):
        parse_assignments(["steps"])


def test_sweep_is_cartesian_in_order():
    points = expand_sweep(["optim.lr=1e-3,1e-4", "film=true,false,true"])
    assert len(points) == 6
    assert points[0] == {"optim.lr": "1e-3", "film": "true"}
    assert points[3] == {"optim.lr": "1e-4", "film": "true"}
    assert expand_sweep(["cameras=[front,top],[top]"]) == [{"cameras": "[front,top]"}, {"cameras": "[top]"}]
    assert [apply_overrides(Cfg(), p).cameras for p in expand_sweep(["cameras=[front,top],[top]"])] == [
        ("front", "top"), ("top",)]


STATS = {"proprio": {"q01": [-1.0] * 23, "q99": [1.0] * 23},
         "proprio_features": {k: [v] * 25 for k, v in (("frame_mean", 0.0), ("frame_std", 1.0),
                                                     ("step_mean", 0.0), ("step_std", 1.0))}}


def test_dict_round_trip_and_get_path():
    cfg = apply_overrides(Cfg(), {"optim.lr": "0.5", "cameras": "a,b"})
    assert from_dict(Cfg, to_dict(cfg)) == cfg
    assert get_path(cfg, "optim.lr") == 0.5
    with pytest.raises(ConfigError, match="unknown field 'stepss'.*did you mean 'steps'"):
        from_dict(Cfg, {"stepss": 1})
    # A checkpoint's config from before a required field existed is named, not a TypeError.
    partial = {k: v for k, v in to_dict(ProprioNorm.from_stats(STATS)).items() if k != "step_std"}
    with pytest.raises(ConfigError, match="norm: field 'step_std' missing"):
        from_dict(ProprioNorm, partial, "norm")


def test_described_keys_name_every_leaf_with_its_type_and_read_back_through_set():
    cfg = apply_overrides(Cfg(), {"cameras": "a,b", "optim.clip": "none", "film": "true"})
    assert list(describe_keys(cfg)) == [
        ("steps", "int", 10), ("film", "bool", True), ("cameras", "tuple[str, ...]", ("a", "b")),
        ("optim.lr", "float", 3e-4), ("optim.clip", "float | None", None),
        ("optim.schedule", "Literal['constant', 'cosine']", "constant"),
    ]
    # the printed values, given back to --set on the defaults, reproduce the config exactly
    assert apply_overrides(Cfg(), {key: cli_value(value) for key, _, value in describe_keys(cfg)}) == cfg
    table = key_table(cfg).splitlines()
    assert table[0] == "[run]" and table[4] == "[optim]"
    assert table[2].split() == ["film", "bool", "true"] and table[6].split() == ["optim.clip", "float", "|", "None", "none"]


def test_registry_closest_match_and_uniqueness():
    reg = Registry("experiment")
    reg.register("ablation_film", 1)
    reg.register("ablation_aux", 2)
    with pytest.raises(ConfigError, match="unknown experiment 'ablaton_film'; did you mean 'ablation_film'"):
        reg.get("ablaton_film")
    with pytest.raises(ConfigError, match="registered twice"):
        reg.register("ablation_aux", 3)
    assert reg.get("ablation_aux") == 2 and reg.names() == ["ablation_film", "ablation_aux"]
