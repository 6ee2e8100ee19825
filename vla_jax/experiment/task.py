"""The VLA training task: the model, the action codec, the composite loss and the loader, wired
into the generic trainer; and `train_and_evaluate`, one run of an experiment arm.

Inside the jitted step the raw action chunk is encoded by the arm's codec (so the loader does
not depend on the action space), the model predicts the normalised chunk, and the composite loss
of `vla_jax.train.objective` is taken against it.

With `model.weights=DIR` the run starts from a converted checkpoint (`base_weights`): its tensors
are laid over the initialised model in the trainer's step-0 program, `<run>/weights_report.json`
says what was loaded, and the tokenizer.model is copied into the run directory, so that the
run's checkpoints (which hold the frozen base with the trained leaves) serve without DIR.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from typing import Any

import jax
import jax.numpy as jnp

from vla_jax.actions.codec import ActionCodec
from vla_jax.actions.proprio import ProprioNorm
from vla_jax.config.overrides import ConfigError, to_dict
from vla_jax.data.loader import Loader, LoaderConfig, LoaderState
from vla_jax.data.stats import read_stats
from vla_jax.data.tokenizer import TOKENIZER_FILE, load_tokenizer
from vla_jax.eval.config import CLOSED_LOOP_FILE, ClosedLoopConfig
from vla_jax.eval.metrics import hand_head_sums, ratios
from vla_jax.eval.offline import OfflineEvaluator
from vla_jax.experiment.config import RunConfig
from vla_jax.experiment.datasets import heldout_datasets, task_names, training_dataset
from vla_jax.experiment.results import BASELINES_FILE, EVALUATION_DIR, save_baselines, write_evaluation
from vla_jax.experiment.spec import RANDOM_WEIGHTS
from vla_jax.inference.checkpoint_policy import Serving
from vla_jax.models import vla
from vla_jax.models.trainable import trainable_mask
from vla_jax.train.objective import composite_loss
from vla_jax.train.step import DataParallel
from vla_jax.train.trainer import Task, TrainResult, train
from vla_jax.weights.pretrained import load_pretrained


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
        max_prompt_len=data.max_prompt_len, workers=data.workers, split=split, shuffle=shuffle, prompt=data.prompt,
        processor=data.processor, tokenizer_dir=config.model.weights or None, tokenizer_sha256=data.tokenizer_sha256,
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


def run_codec(config: RunConfig, stats: dict) -> ActionCodec:
    """The arm's action codec on the dataset's statistics (kept in every checkpoint)."""
    return ActionCodec.from_stats(stats, config.actions.kind, config.actions.n_components, config.actions.normalization)


def base_weights(config: RunConfig, run_dir: str) -> dict | None:
    """The converted tensors the run starts from (None: initialised), checked against the model's
    shapes before any data or step; writes `<run_dir>/weights_report.json` and prints its summary.
    The paper size does not start from initialised weights unless told `model.weights=random`."""
    weights = config.model.weights
    if weights == RANDOM_WEIGHTS or (weights == "" and config.size != "paper"):
        return None
    if weights == "":
        raise ConfigError("size 'paper' fine-tunes OpenVLA: set model.weights=DIR, a directory written by "
                          "python -m vla_jax.weights.convert --from openvla, or model.weights=random (benchmarks)")
    abstract = jax.eval_shape(lambda: vla.init(jax.random.PRNGKey(0), config.model))
    try:
        tensors, report = load_pretrained(weights, abstract)
        if config.data.processor == "openvla":
            tokenizer = load_tokenizer("openvla", weights, config.data.tokenizer_sha256)
            if tokenizer.vocab_size > config.model.llm.vocab_size:
                raise ValueError(f"{weights}/{TOKENIZER_FILE}: {tokenizer.vocab_size} pieces; the LLM's "
                                 f"vocabulary has {config.model.llm.vocab_size} (model.llm.vocab_size)")
    except (OSError, ValueError) as err:
        raise ConfigError(f"model.weights: {err}") from None
    if config.data.processor == "openvla":
        shutil.copyfile(os.path.join(weights, TOKENIZER_FILE), os.path.join(run_dir, TOKENIZER_FILE))
    report.write(run_dir)
    print(report.summary())
    return tensors


def build_task(config: RunConfig, dataset_dir, stats: dict, model: vla.VLAConfig, codec: ActionCodec,
               evaluator: OfflineEvaluator | None, pretrained: dict | None = None) -> tuple[Task, RunConfig]:
    """The trainer's Task for this run (the dataset's `stats`, the run's `model` config and
    `codec`), and the config with `train.epochs` turned into steps; `pretrained` (from
    `base_weights`) is laid over the initialised parameters."""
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
        loss, terms = composite_loss(outputs, target, batch, config.loss, codec)
        if hand_head:  # the hand head's readings as the offline evaluation names them (NaN: none in the batch)
            terms |= ratios(hand_head_sums(outputs["hand_keypoints"].astype(jnp.float32), batch["keypoints"],
                                           batch["keypoints_visible"], outputs["target_logits"],
                                           batch["target_cube"], config.data.cameras, config.data.sim_image_size))
        return loss, terms

    task = Task(
        init=lambda rng: vla.init(rng, model),
        trainable_mask=lambda params: trainable_mask(params, train_base=config.train.train_base),
        loss_fn=loss_fn,
        batches=LoaderBatches(loader),
        evaluate=evaluator,
        meta={"config": to_dict(config), "model": to_dict(model), "stats": stats, "serving": to_dict(serving(config)),
              "closed_loop": to_dict(closed_loop_config(config))},
        pretrained=pretrained,
    )
    return task, config


def train_and_evaluate(config: RunConfig, run_dir: str, exp_dir: str, resume: bool = False) -> TrainResult:
    """One run: dataset (generated if missing), training, offline evaluation, baselines.

    Writes `<run_dir>/evaluation/offline.json` (the validation split's metrics), with
    `eval.closed_loop.n_worlds` > 0 `<run_dir>/evaluation/closed_loop.json` (success rates in
    simulated worlds, vla_jax/eval/results.py) and every episode's outcome beside it
    (`closed_loop_outcomes.csv`), and, if the experiment has none yet,
    `<exp_dir>/baselines.json` (offline baselines; with closed loop also the scripted
    teleoperator, hold still and mean action rolled out on the same episodes).
    """
    os.makedirs(run_dir, exist_ok=True)
    pretrained = base_weights(config, run_dir)
    dataset_dir = training_dataset(config.data)
    stats = read_stats(dataset_dir)
    parallel = DataParallel()
    splits = evaluation_loaders(config, dataset_dir, heldout_datasets(config.data), stats)
    model, codec = model_config(config, stats), run_codec(config, stats)
    evaluator = OfflineEvaluator(config.actions, codec, config.loss, config.eval, model, stats, splits, parallel,
                                 config.data.sim_image_size)
    task, config = build_task(config, dataset_dir, stats, model, codec, evaluator, pretrained)
    result = train(task, config.train, run_dir, seed=config.seed, resume=resume, parallel=parallel)
    write_evaluation(run_dir, "offline", result.eval_metrics["val"])
    for split, metrics in result.eval_metrics.items():
        if split != "val":
            write_evaluation(run_dir, f"offline_{split}", {f"{split}/{k}": v for k, v in metrics.items()})
    closed_loop = closed_loop_config(config)
    baselines = None if os.path.exists(os.path.join(exp_dir, BASELINES_FILE)) else evaluator.baselines()
    if closed_loop.n_worlds:
        # Imported here: the simulator is only needed when closed-loop evaluation is on.
        from vla_jax.eval.closed_loop import baseline_metrics, evaluate_checkpoint, write_closed_loop

        # The final checkpoint, served as the model host serves it. closed_loop.json is written
        # last and whole, so one that exists is complete: a resumed run does not roll out again.
        evaluation = os.path.join(run_dir, EVALUATION_DIR)
        if not os.path.exists(os.path.join(evaluation, f"{CLOSED_LOOP_FILE}.json")):
            write_closed_loop(evaluation, evaluate_checkpoint(run_dir, closed_loop, result.final_step, progress=True))
        if baselines is not None:
            floor_and_ceiling = baseline_metrics(stats, closed_loop, config.data.chunk, config.actions.n_components,
                                                 config.actions.normalization, progress=True)
            for name, metrics in floor_and_ceiling.items():
                baselines[name] = {**baselines.get(name, {}), **metrics}
    if baselines is not None:
        save_baselines(exp_dir, baselines)
    return result


def serving(config: RunConfig) -> Serving:
    """How the run's checkpoints are served (kept in every checkpoint)."""
    return Serving(name=config.arm, size=config.size, cameras=config.data.cameras,
                   max_prompt_len=config.data.max_prompt_len, actions=config.actions,
                   processor=config.data.processor, tokenizer_sha256=config.data.tokenizer_sha256)


def closed_loop_config(config: RunConfig) -> ClosedLoopConfig:
    """The run's closed-loop evaluation: its own task and collaborators unless named, rendered at
    the resolution the simulator recorded its data with."""
    data = config.data
    return config.eval.closed_loop.resolve(tuple(task_names(data.task)), data.collaborators + data.heldout_collaborators,
                                           data.sim_image_size)

