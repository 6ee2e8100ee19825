"""The VLA training task: the model, the action codec, the composite loss and the loader, wired
into the generic trainer; and `train_and_evaluate`, one run of an experiment arm.

Inside the jitted step the raw action chunk is encoded by the arm's codec (so the loader does
not depend on the action space), the model predicts the normalised chunk, and the composite loss
of `vla_jax.train.objective` is taken against it.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax

from vla_jax.actions.codec import ActionCodec
from vla_jax.config.overrides import to_dict
from vla_jax.data.loader import Loader, LoaderConfig, LoaderState
from vla_jax.data.stats import read_stats
from vla_jax.experiment.config import RunConfig
from vla_jax.experiment.datasets import heldout_datasets, task_names, training_dataset
from vla_jax.experiment.results import BASELINES_FILE, save_baselines, write_evaluation
from vla_jax.models import vla
from vla_jax.models.proprio import ProprioNorm
from vla_jax.models.trainable import trainable_mask
from vla_jax.train.evaluate import OfflineEvaluator
from vla_jax.train.objective import composite_loss
from vla_jax.train.step import DataParallel
from vla_jax.train.trainer import Task, TrainResult, train


class LoaderBatches:
    """The data loader as the trainer's BatchSource: endless batches, position saved/restored."""

    def __init__(self, loader: Loader):
        self.loader = loader
        self._iterator = None

    def __iter__(self):
        return self

    def __next__(self):
        if self._iterator is None:
            self._iterator = iter(self.loader)
        return next(self._iterator)

    def get_state(self) -> dict[str, Any]:
        return self.loader.state.to_dict()

    def set_state(self, state: dict[str, Any]) -> None:
        if self._iterator is not None:
            raise RuntimeError("the loader position can only be restored before the first batch")
        self.loader.restore(LoaderState.from_dict(state))


def loader_config(config: RunConfig, batch_size: int, split: str, shuffle: bool, seed: int) -> LoaderConfig:
    data = config.data
    return LoaderConfig(
        batch_size=batch_size, history=data.history, chunk=data.chunk,
        image_size=config.model.image_size, cameras=data.cameras, seed=seed,
        max_prompt_len=data.max_prompt_len, workers=data.workers, split=split, shuffle=shuffle,
    )


def model_config(config: RunConfig, stats: dict) -> vla.VLAConfig:
    """The run's model config with the dataset's proprio normaliser (kept in every checkpoint)."""
    return dataclasses.replace(config.model, proprio_norm=ProprioNorm.from_stats(stats))


def evaluation_loaders(config: RunConfig, dataset_dir, heldout: dict, stats: dict) -> dict[str, Loader]:
    """"val": the training collaborators' validation split; "val_<C>": every frame of a held-out
    collaborator's dataset (all unseen in training; its "train" split is the larger part)."""
    def make(directory, split):
        return Loader(directory, loader_config(config, config.eval.batch_size, split, True, 0), stats=stats)

    return {"val": make(dataset_dir, "val"), **{f"val_{c}": make(d, "train") for c, d in heldout.items()}}


def build_task(config: RunConfig, dataset_dir, evaluator: OfflineEvaluator | None) -> tuple[Task, RunConfig]:
    """The trainer's Task for this run, and the config with `train.epochs` turned into steps."""
    stats = read_stats(dataset_dir)
    codec = ActionCodec.from_stats(stats, config.actions.kind, config.actions.n_components,
                                   config.actions.normalization)
    model = model_config(config, stats)
    # Each host loads its own slice of the global batch, from its own seeded frame stream.
    per_host = config.train.batch_size // jax.process_count()
    seed = config.seed + 1000 * jax.process_index()
    loader = Loader(dataset_dir, loader_config(config, per_host, "train", True, seed), stats=stats)
    if config.train.epochs > 0:
        steps = max(1, config.train.epochs * loader.num_frames // config.train.batch_size)
        config = dataclasses.replace(config, train=dataclasses.replace(config.train, steps=steps))
    hand_head = config.loss.aux_weight > 0

    def loss_fn(params, batch, rng):
        outputs, _ = vla.apply(params, batch, model, train=True, rng=rng, hand_head=hand_head)
        target = codec.encode(batch["raw_actions"], batch["state"])
        return composite_loss(outputs, target, batch, config.loss)

    task = Task(
        init=lambda rng: vla.init(rng, model),
        trainable_mask=lambda params: trainable_mask(params, train_base=config.train.train_base),
        loss_fn=loss_fn,
        batches=LoaderBatches(loader),
        evaluate=evaluator,
        meta={"config": to_dict(config), "model": to_dict(model), "stats": stats},
    )
    return task, config


def train_and_evaluate(config: RunConfig, run_dir: str, exp_dir: str, resume: bool = False) -> TrainResult:
    """One run: dataset (generated if missing), training, offline evaluation, baselines.

    Writes `<run_dir>/evaluation/offline.json` (the validation split's metrics), with
    `eval.closed_loop.n_worlds` > 0 `<run_dir>/evaluation/closed_loop.json` (success rates in
    simulated worlds, vla_jax/eval/results.py), and, if the experiment has none yet,
    `<exp_dir>/baselines.json` (offline baselines; with closed loop also the scripted
    teleoperator, hold still and mean action rolled out on the same episodes).
    """
    dataset_dir = training_dataset(config.data)
    stats = read_stats(dataset_dir)
    parallel = DataParallel()
    splits = evaluation_loaders(config, dataset_dir, heldout_datasets(config.data), stats)
    evaluator = OfflineEvaluator(config, model_config(config, stats), stats, splits, parallel)
    task, config = build_task(config, dataset_dir, evaluator)
    result = train(task, config.train, run_dir, seed=config.seed, resume=resume, parallel=parallel)
    write_evaluation(run_dir, "offline", result.eval_metrics["val"])
    for split, metrics in result.eval_metrics.items():
        if split != "val":
            write_evaluation(run_dir, f"offline_{split}", {f"{split}/{k}": v for k, v in metrics.items()})
    closed_loop = closed_loop_config(config)
    baselines = None if os.path.exists(os.path.join(exp_dir, BASELINES_FILE)) else evaluator.baselines()
    if closed_loop.n_worlds:
        # Imported here: the simulator (MuJoCo, whose GL backend must be chosen before its first
        # import) is only needed when closed-loop evaluation is on.
        os.environ.setdefault("MUJOCO_GL", "egl")
        from vla_jax.eval.closed_loop import CLOSED_LOOP_FILE, baseline_metrics, evaluate_checkpoint

        # The final checkpoint, served as the model host serves it.
        write_evaluation(run_dir, CLOSED_LOOP_FILE, evaluate_checkpoint(run_dir, closed_loop, result.final_step, progress=True))
        if baselines is not None:
            floor_and_ceiling = baseline_metrics(stats, closed_loop, config.data.chunk, config.actions.n_components,
                                                 config.actions.normalization, progress=True)
            for name, metrics in floor_and_ceiling.items():
                baselines[name] = {**baselines.get(name, {}), **metrics}
    if baselines is not None:
        save_baselines(exp_dir, baselines)
    return result


def closed_loop_config(config: RunConfig):
    """The run's closed-loop evaluation: its own task and collaborators unless named, rendered at
    the resolution the simulator recorded its data with."""
    data = config.data
    return config.eval.closed_loop.resolve(tuple(task_names(data.task)), data.collaborators + data.heldout_collaborators,
                                           data.sim_image_size)

