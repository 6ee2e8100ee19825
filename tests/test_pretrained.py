"""Runs that start from converted weights (`model.weights=DIR`): the `paper` experiment at a tiny
stand-in size, on a tiny checkpoint in OpenVLA's layout made here (tests/openvla_fixtures.py).

The stand-in is the `tiny` architecture with the paper's recipe where it matters here: LoRA and
FiLM trained, the converted base frozen, OpenVLA's processor (prompt template, SentencePiece,
bicubic resize). The run trains, is evaluated offline and in closed loop, and its checkpoint is
served with the converted directory gone. Each refusal is one line on stderr, no traceback.
"""

import dataclasses
import json
import re
import shutil

import jax
import numpy as np
import pytest
from flax import traverse_util

pytest.importorskip("torch")
pytest.importorskip("timm")
pytest.importorskip("transformers")

from configs.arms import ARMS  # noqa: E402
from configs.sizes import SIZES  # noqa: E402
from experiments.registry import EXPERIMENTS  # noqa: E402
from experiments.run import main  # noqa: E402
from tests.experiment_fixtures import TINY as TINY_PRESET, write_tiny_dataset  # noqa: E402
from tests.openvla_fixtures import timm_features, train_tokenizer, write_openvla_checkpoint  # noqa: E402
from vla_jax.config.overrides import from_dict, parse_assignments  # noqa: E402
from vla_jax.control.planner import PICK_PROMPT  # noqa: E402
from vla_jax.data.stats import read_stats  # noqa: E402
from vla_jax.data.tokenizer import file_sha256  # noqa: E402
from vla_jax.experiment.config import RunConfig  # noqa: E402
from vla_jax.experiment.datasets import training_dataset  # noqa: E402
from vla_jax.experiment.runner import Launch, plan  # noqa: E402
from vla_jax.experiment.task import base_weights, build_task, model_config, run_codec  # noqa: E402
from vla_jax.inference.checkpoint_policy import CheckpointPolicy  # noqa: E402
from vla_jax.inference.policy import run_policy  # noqa: E402
from vla_jax.models import sizes, vla  # noqa: E402
from vla_jax.serve.__main__ import main as serve_main  # noqa: E402
from vla_jax.serve.client import PolicyClient  # noqa: E402
from vla_jax.serve.server import PolicyServer, ServerLimits, ServerThread  # noqa: E402
from vla_jax.train.checkpoint import Checkpointer  # noqa: E402
from vla_jax.train.state import overlay_params  # noqa: E402
from vla_jax.train.trainer import train  # noqa: E402
from vla_jax.weights import convert  # noqa: E402
from vla_jax.weights.architecture import write_model_config  # noqa: E402
from vla_jax.weights.pretrained import WEIGHTS_REPORT_FILE  # noqa: E402
from vla_jax.weights.safetensors_io import SafetensorsFile, write_streaming  # noqa: E402


TINY = sizes.get_config("tiny")
STAND_IN = ("model.lora.rank=4", "model.film=true", "train.train_base=false", "data.max_prompt_len=64")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_tiny_dataset(root, "A", TINY_PRESET["data.episodes"], 0)
    return root


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """(converted directory, the reference torch modules)."""
    root = tmp_path_factory.mktemp("weights")
    modules = write_openvla_checkpoint(root / "openvla", TINY)
    convert.convert("openvla", root / "openvla", root / "converted", TINY)
    return root / "converted", modules


def paper_run(data_root, workdir, weights, *extra):
    return main(["--exp", "paper", "--size", "tiny", "--workdir", str(workdir), "--set", f"data.root={data_root}",
                 f"model.weights={weights}", *STAND_IN, *extra])


def run_config(run_dir) -> RunConfig:
    return from_dict(RunConfig, json.loads((run_dir / "config.json").read_text()))


def flat(tree):
    return {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(tree).items()}


def assert_equals_converted(frozen: dict, weights_dir):
    file = SafetensorsFile(weights_dir / "params.safetensors")
    assert sorted(frozen) == sorted(file.keys())  # the frozen base is exactly what was converted
    for key, value in frozen.items():
        np.testing.assert_array_equal(value, file.read(key))


def observation(cameras, seed=0):
    rng = np.random.default_rng(seed)
    proprio = rng.normal(scale=0.3, size=(1, 2, 23)).astype(np.float32)
    proprio[..., 3:7] /= np.linalg.norm(proprio[..., 3:7], axis=-1, keepdims=True)
    return {"images": {c: rng.integers(0, 256, (1, 24, 24, 3), dtype=np.uint8) for c in cameras},
            "proprio": proprio, "prompt": [PICK_PROMPT]}


@pytest.fixture(scope="module")
def trained(data_root, converted, tmp_path_factory):
    """The stand-in paper run from its own copy of the converted directory (closed loop: 1 world,
    2 control steps); returns (run directory, weights copy)."""
    workdir = tmp_path_factory.mktemp("runs")
    weights = shutil.copytree(converted[0], workdir / "weights")
    assert paper_run(data_root, workdir, weights, "eval.closed_loop.n_worlds=1", "eval.closed_loop.rollout.max_steps=2") == 0
    return workdir / "paper" / "full" / "seed_0", weights


def test_the_run_reports_its_weights_and_records_its_tokenizer(trained, capsys):
    run, weights = trained
    report = json.loads((run / WEIGHTS_REPORT_FILE).read_text())
    conversion = json.loads((weights / "report.json").read_text())
    assert report["kind"] == "openvla" and report["loaded"] == sorted(conversion["converted"])
    assert report["unused"] == sorted(conversion["unused"])  # the LM head, the towers' final norms and MAP head
    assert report["initialised"] and all(k.split("/")[0] in ("action_head", "hand_head", "proprio_projector")
                                         or "lora_" in k or "film" in k for k in report["initialised"])
    config = run_config(run)
    assert (config.data.processor, config.model.weights) == ("openvla", str(weights))
    assert config.data.tokenizer_sha256 == file_sha256(weights / "tokenizer.model") == file_sha256(run / "tokenizer.model")
    assert {"offline.json", "closed_loop.json"} <= {p.name for p in (run / "evaluation").iterdir()}


def test_step_zero_base_is_the_converted_one_and_computes_the_converted_model(data_root, converted, tmp_path):
    weights, modules = converted
    # One step at learning rate 0 leaves every leaf as the trainer's step-0 program built it.
    overrides = parse_assignments([f"data.root={data_root}", f"model.weights={weights}", *STAND_IN,
                                   "train.optimizer.lr=1e-30", "train.steps=1"])
    ((_, config),) = plan(EXPERIMENTS.get("paper"), ARMS, SIZES, Launch(size="tiny", overrides=overrides))
    dataset_dir = training_dataset(config.data)
    stats = read_stats(dataset_dir)
    model = model_config(config, stats)
    task, config = build_task(config, dataset_dir, stats, model, run_codec(config, stats), None,
                              base_weights(config, str(tmp_path)))
    state = train(task, config.train, tmp_path / "run").state
    assert_equals_converted(flat(state.frozen), weights)

    # LoRA and FiLM at their initial values: the same numbers as the converted model without them.
    batch = next(task.batches)
    # Jitted: op by op, every primitive of the model would compile on its own.
    apply = jax.jit(vla.apply, static_argnums=2, static_argnames="train")
    outputs, aux = apply(state.params, batch, model, train=False)
    plain = dataclasses.replace(model, lora=convert.NO_LORA, film=False)
    plain_params = overlay_params(overlay_params(vla.init(jax.random.key(1), plain), state.params),
                                  convert.load_params(weights))
    plain_outputs, plain_aux = apply(plain_params, batch, plain, train=False)
    for name in ("dino/patches", "siglip/patches", "projector/patches", "llm/hidden"):
        np.testing.assert_allclose(aux[name], plain_aux[name], atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(outputs["actions"], plain_outputs["actions"], atol=1e-5, rtol=1e-5)
    # ... and the towers the PyTorch references' features on the loader's pixels.
    for tower in ("dino", "siglip"):
        reference = timm_features(modules[tower], np.asarray(batch[f"pixels_{tower}"][0]))
        np.testing.assert_allclose(aux[f"{tower}/patches"][0], reference, atol=1e-4, rtol=1e-4)


def test_frozen_base_is_still_the_converted_one_after_training(trained):
    run, weights = trained
    params = flat(Checkpointer(run / "checkpoints").restore_params())
    base = set(SafetensorsFile(weights / "params.safetensors").keys())
    assert_equals_converted({k: v for k, v in params.items() if k in base}, weights)
    assert all("lora_" in k or "film" in k or k.split("/")[0] in ("action_head", "hand_head", "proprio_projector")
               for k in set(params) - base)  # every other leaf is one the run trained
    assert any(np.abs(v).max() > 0 for k, v in params.items() if k.endswith("lora_b"))  # LoRA did train


def test_the_checkpoint_serves_without_the_converted_directory(trained):
    run, weights = trained
    config = run_config(run)
    obs = observation(config.data.cameras)
    expected = run_policy(CheckpointPolicy.load(run), obs)
    shutil.rmtree(weights)
    policy = CheckpointPolicy.load(run)
    with ServerThread(PolicyServer(policy, ServerLimits(max_worlds=1), port=0)) as server, \
            PolicyClient(server.uri, timeout_s=60) as client:
        result = client.infer(**obs)
    assert result.actions.shape == (1, config.data.chunk, 23) and np.all(np.isfinite(result.actions))
    np.testing.assert_array_equal(result.actions, expected)


def one_line_error(capsys, exit_message: str = "") -> str:
    """The one `error: ...` line a command wrote to stderr (or exited with), asserting nothing else."""
    err = capsys.readouterr().err + exit_message
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def test_a_checkpoint_with_another_tokenizer_is_refused(trained, tmp_path, capsys):
    copy = shutil.copytree(trained[0], tmp_path / "run")
    train_tokenizer(tmp_path, vocab_size=300)
    shutil.copyfile(tmp_path / "tokenizer.model", copy / "tokenizer.model")
    assert serve_main(["--checkpoint", str(copy), "--port", "0"]) == 1  # what `python -m vla_jax.serve` exits with
    err = capsys.readouterr().err  # the server's log lines, then its one error line
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert "Traceback" not in err and len(errors) == 1, err
    assert re.search(r"tokenizer.model: wrong tokenizer: its sha256 is [0-9a-f]{16}\.\.\., the run was trained with", errors[0])


def test_a_missing_tensor_stops_the_run_naming_it(data_root, converted, tmp_path, capsys):
    weights = shutil.copytree(converted[0], tmp_path / "weights")
    source = SafetensorsFile(converted[0] / "params.safetensors")
    kept = [k for k in source.keys() if k != "llm/layers_1/attn/k_proj/kernel"]
    write_streaming(weights / "params.safetensors", [(k, source.shape(k), source.dtype(k)) for k in kept], source.read)
    assert paper_run(data_root, tmp_path / "runs", weights) == 2
    assert "params.safetensors: parameter llm/layers_1/attn/k_proj/kernel missing" in one_line_error(capsys)
    assert not (tmp_path / "runs" / "paper" / "full" / "seed_0" / "checkpoints").exists()


def test_a_directory_converted_for_another_size_stops_the_run_naming_the_parameter(data_root, converted, tmp_path, capsys):
    weights = shutil.copytree(converted[0], tmp_path / "weights")
    write_model_config(weights, "openvla", sizes.get_config("small"))  # the tensors stay tiny's
    assert paper_run(data_root, tmp_path / "runs", weights) == 2
    line = one_line_error(capsys)
    assert re.search(r"parameter dino/\S+ has shape \(\d+(, \d+)*,?\); the run's model needs \(\d+(, \d+)*,?\)", line), line


def test_the_paper_size_refuses_to_train_from_initialised_weights(data_root, tmp_path, capsys):
    assert main(["--exp", "paper", "--workdir", str(tmp_path), "--set", f"data.root={data_root}"]) == 2
    assert "size 'paper' fine-tunes OpenVLA: set model.weights=DIR" in one_line_error(capsys)
    assert main(["--exp", "paper", "--workdir", str(tmp_path), "--set", "model.weights=/nonexistent"]) == 2
    assert "model.weights=/nonexistent: no such directory" in one_line_error(capsys)
