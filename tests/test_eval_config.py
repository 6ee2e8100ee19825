"""Closed-loop configs: resolving a run's own tasks and collaborators, and clear errors."""

import pytest

from vla_jax.eval.config import ClosedLoopConfig, RolloutConfig


def test_resolve_fills_only_what_is_empty():
    resolved = ClosedLoopConfig(n_worlds=4).resolve(("pick_then_pass",), ("A", "B", "A"), render_size=64)
    assert resolved.tasks == ("pick_then_pass",) and resolved.collaborators == ("A", "B")
    assert resolved.rollout.render_size == 64 and resolved.n_worlds == 4
    explicit = ClosedLoopConfig(tasks=("pass",), collaborators=("B",)).resolve(("pick",), ("A",), 32)
    assert explicit.tasks == ("pass",) and explicit.collaborators == ("B",)


@pytest.mark.parametrize("kwargs, message", [
    ({"engine": "gpu"}, "engine"),
    ({"render_size": 4}, "render_size"),
    ({"max_steps": -1}, "max_steps"),
    ({"videos": 2}, "video_dir"),
])
def test_bad_rollout_configs_name_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RolloutConfig(**kwargs)


def test_bad_closed_loop_config_and_unresolved_evaluation():
    with pytest.raises(ValueError, match="n_worlds"):
        ClosedLoopConfig(n_worlds=-1)
    from vla_jax.eval.closed_loop import evaluate_policy
    from vla_jax.eval.policies import HoldStillPolicy

    with pytest.raises(ValueError, match="tasks and collaborators"):
        evaluate_policy(HoldStillPolicy(), ClosedLoopConfig())
