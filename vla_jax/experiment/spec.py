"""What a named experiment is, and how one run's config is resolved from it.

Resolution order (later wins): the `RunConfig` defaults, the size preset (`--size`), the
experiment's own overrides, the arm's overrides, the sweep point (`--sweep` or the experiment's
`sweep()`), and last the user's `--set`. Every layer goes through `apply_overrides`, so every
key and value is type-checked the same way.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Iterable, Literal, Mapping

from vla_jax.actions.codec import ActionSpaceConfig
from vla_jax.config.overrides import ConfigError, apply_overrides
from vla_jax.config.registry import Registry
from vla_jax.data.tokenizer import TOKENIZER_FILE, file_sha256
from vla_jax.eval.config import EvalConfig
from vla_jax.experiment.config import DataConfig, RunConfig
from vla_jax.models import sizes as model_sizes
from vla_jax.train.config import TrainConfig
from vla_jax.train.objective import LossConfig
from vla_jax.weights.architecture import with_architecture

Overrides = Mapping[str, Any]
DEFAULT_SIZE = "small"  # an experiment's size preset unless it names another


@dataclasses.dataclass(frozen=True)
class Arm:
    """One configuration of an ablation: a name and the overrides that define it."""

    name: str
    description: str
    overrides: Overrides


@dataclasses.dataclass(frozen=True)
class SizePreset:
    """`--size`: the model size and the run length / data volume that fit it."""

    name: str
    description: str
    model_size: str  # a name in vla_jax.models.sizes
    overrides: Overrides


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    # "ablation": train every arm, compare on the offline metrics. "overfitting": train on one
    # collaborator, evaluate the aux loss on it and on held-out collaborators during training.
    # "action_space": no training, the dataset's action-space analysis.
    kind: Literal["ablation", "overfitting", "action_space"]
    arms: tuple[str, ...] = ("full",)
    size: str = DEFAULT_SIZE
    seeds: int = 1
    overrides: Overrides = dataclasses.field(default_factory=dict)
    # Sweeps as data next to the experiment: a function yielding override dicts, one run each.
    sweep: Callable[[], Iterable[Overrides]] | None = None


# Fields that follow other sections (set those instead); see `finalize`.
DERIVED_KEYS = ("model.chunk", "model.proprio_history", "model.action_dim", "data.processor", "data.tokenizer_sha256")
RANDOM_WEIGHTS = "random"


def default_run_config(experiment: str, arm: str, seed: int, size: SizePreset) -> RunConfig:
    return RunConfig(
        experiment=experiment, arm=arm, seed=seed, size=size.name,
        data=DataConfig(), actions=ActionSpaceConfig(), loss=LossConfig(),
        model=model_sizes.get_config(size.model_size), train=TrainConfig(), eval=EvalConfig(),
    )


def action_dim(actions: ActionSpaceConfig) -> int:
    """A: 6 + k for the compact action space, 23 for raw actions."""
    return 6 + actions.n_components if actions.kind == "compact" else 23


def finalize(config: RunConfig) -> RunConfig:
    """Makes the model agree with the data and action space it is trained on and, with
    `model.weights=DIR`, with the converted directory: its architecture (model_config.json) and,
    where it has a LLaMA tokenizer.model, OpenVLA's processor with that file's hash."""
    model = config.model
    if config.data.image_size:
        # Both towers read the same grid (VLAConfig checks it), so they change together.
        model = dataclasses.replace(model, siglip=dataclasses.replace(model.siglip, image_size=config.data.image_size),
                                    dino=dataclasses.replace(model.dino, image_size=config.data.image_size))
    model = dataclasses.replace(
        model, chunk=config.data.chunk, proprio_history=config.data.history,
        action_dim=action_dim(config.actions),
    )
    data = config.data
    if model.weights not in ("", RANDOM_WEIGHTS):
        weights = os.path.abspath(model.weights)
        try:
            model = with_architecture(dataclasses.replace(model, weights=weights), weights)
        except (OSError, ValueError) as err:
            raise ConfigError(f"model.weights: {err}") from None
        tokenizer = os.path.join(weights, TOKENIZER_FILE)
        if os.path.isfile(tokenizer):
            data = dataclasses.replace(data, processor="openvla", tokenizer_sha256=file_sha256(tokenizer))
    return dataclasses.replace(config, model=model, data=data)


def resolve_run_config(
    experiment: Experiment,
    arm: Arm,
    size: SizePreset,
    seed: int,
    sweep_point: Overrides = {},
    user: Overrides = {},
) -> RunConfig:
    """The config of one run (see the module docstring for the layering)."""
    derived = [k for layer in (sweep_point, user) for k in layer if k in DERIVED_KEYS]
    if derived:
        raise ConfigError(
            f"config key '{derived[0]}' follows data.chunk, data.history, the action space and "
            "model.weights; set those instead"
        )
    config = default_run_config(experiment.name, arm.name, seed, size)
    for layer, overrides in (
        (f"size '{size.name}'", size.overrides),
        (f"experiment '{experiment.name}'", experiment.overrides),
        (f"arm '{arm.name}'", arm.overrides),
        ("sweep", sweep_point),
        ("--set", user),
    ):
        try:
            config = apply_overrides(config, overrides)
        except ConfigError as err:
            raise ConfigError(f"{layer}: {err}") from None
    return validate(finalize(config))


def validate(config: RunConfig) -> RunConfig:
    """Cross-field checks that a single field's type cannot express."""
    if config.loss.action != "l1" and config.actions.kind != "compact":
        raise ConfigError(
            f"loss.action={config.loss.action!r} needs actions.kind='compact' (the directional loss "
            "acts on the delta-position and rotation-vector triples), got actions.kind="
            f"{config.actions.kind!r}"
        )
    if config.train.batch_size % config.train.accum_steps:
        raise ConfigError(f"config key 'train.batch_size': {config.train.batch_size} is not allowed (expected a "
                          f"multiple of train.accum_steps={config.train.accum_steps})")
    return config


def check_registries(experiments: Registry[Experiment], arms: Registry[Arm], sizes: Registry[SizePreset]) -> None:
    """Every experiment names known arms and a known size (run at import time by the registry)."""
    for name in experiments:
        exp = experiments.get(name)
        for arm in exp.arms:
            if arm not in arms:
                raise ConfigError(f"experiment '{name}' names unknown arm '{arm}' (known: {arms.names()})")
        if exp.size not in sizes:
            raise ConfigError(f"experiment '{name}' names unknown size '{exp.size}' (known: {sizes.names()})")
