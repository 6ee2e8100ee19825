"""Every registered experiment resolves and runs 2 steps at `tiny`; CLI errors are clear.

The runs use tiny datasets built from synthetic recordings (tests/experiment_fixtures.py) under
the cache names the experiments look up. Identical programs across experiments (the `full` arm
appears in several) are compiled once through JAX's persistent compilation cache.
"""

import csv
import json
import os
import pathlib
import re

import jax
import pytest
from jax.experimental.compilation_cache import compilation_cache

from configs.arms import ARMS
from configs.sizes import SIZES
from experiments.registry import EXPERIMENTS
from experiments.run import main
from tests.experiment_fixtures import tiny_data_root
from vla_jax.experiment.runner import Launch, plan
from vla_jax.train.logging import read_metrics


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return tiny_data_root(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module", autouse=True)
def compile_cache(tmp_path_factory):
    previous = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    compilation_cache.reset_cache()
    yield
    jax.config.update("jax_compilation_cache_dir", previous[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", previous[1])
    compilation_cache.reset_cache()


def _run(name, data_root, workdir, *extra):
    return main(["--exp", name, "--size", "tiny", "--workdir", str(workdir),
                 "--set", f"data.root={data_root}", *extra])


def test_every_experiment_resolves_at_every_size():
    for name in EXPERIMENTS:
        for size in SIZES:
            runs = plan(EXPERIMENTS.get(name), ARMS, SIZES, Launch(size=size))
            assert [label for label, _ in runs] == list(EXPERIMENTS.get(name).arms)


def test_the_readme_lists_every_experiment():
    readme = (pathlib.Path(__file__).parent.parent / "README.md").read_text()
    listed = set(re.findall(r"^\| ((?:`\w+`(?:, )?)+) \|", readme, flags=re.MULTILINE))
    names = {name for row in listed for name in re.findall(r"`(\w+)`", row)}
    assert set(EXPERIMENTS) - names == set(), "README.md's experiment table misses these"


def test_arms_change_what_they_say():
    configs = {label: cfg for label, cfg in plan(EXPERIMENTS.get("ablation_all"), ARMS, SIZES, Launch(size="tiny"))}
    full = configs["full"]
    assert (full.actions.kind, full.loss.action, full.model.film, full.loss.aux_weight > 0) == ("compact", "l1", False, True)
    assert configs["+film"].model.film and configs["-aux"].loss.aux_weight == 0
    assert configs["-postproc"].actions.kind == "identity" and configs["-postproc"].model.action_dim == 23
    assert configs["+directional"].loss.action == "directional"
    assert configs["+directional_literal"].loss.action == "directional_literal"
    paper = plan(EXPERIMENTS.get("paper"), ARMS, SIZES, Launch())[0][1]
    assert (paper.train.batch_size, paper.train.epochs, paper.model.lora.rank, paper.model.chunk,
            paper.model.proprio_history, paper.model.head_hidden, paper.train.optimizer.lr) == (24, 20, 32, 16, 2, 1024, 3e-4)
    # The measured GPU choices: scanned + rematerialised LLM, cuDNN attention there, XLA's in the ViTs.
    assert (paper.model.llm.scan_layers, paper.model.llm.remat_policy, paper.model.llm.attention,
            paper.model.siglip.attention, paper.model.dino.attention) == (True, "nothing_saveable", "cudnn", "xla", "xla")


@pytest.mark.parametrize("name", EXPERIMENTS.names())
def test_every_experiment_runs_two_steps_at_tiny(name, data_root, workdir):
    assert _run(name, data_root, workdir) == 0
    exp_dir = workdir / name
    assert (exp_dir / "results.md").exists() and (exp_dir / "results.csv").exists()
    experiment = EXPERIMENTS.get(name)
    if experiment.kind == "action_space":
        assert "principal components explain" in (exp_dir / "results.md").read_text()
        assert (exp_dir / "figures" / "hand_pca.png").exists()
        return
    rows = list(csv.DictReader(open(exp_dir / "results.csv")))
    assert [r["run"] for r in rows if r["kind"] == "arm"] == list(experiment.arms)
    assert {r["run"] for r in rows if r["kind"] == "baseline"} == {"zero delta", "mean action"}
    for arm in experiment.arms:
        run = exp_dir / arm / "seed_0"
        train = read_metrics(run, "train")
        assert [r["step"] for r in train] == [1, 2]
        assert {"loss", "action_loss", "grad_norm", "lr"} <= set(train[0])
        evaluation = json.load(open(run / "evaluation" / "offline.json"))
        assert {"position_m", "rotation_rad", "joints_rad", "compact_l1"} <= set(evaluation)
        assert json.load(open(run / "config.json"))["arm"] == arm
    assert (exp_dir / "figures" / "loss_curves.png").exists()
    if experiment.kind == "overfitting":
        assert "val_B/aux_loss" in rows[0] or "val_B/aux_loss_mean" in rows[0]
        assert (exp_dir / "figures" / "trainer_overfitting.png").exists()


def test_rerun_skips_finished_runs_and_seeds_and_sweeps(data_root, workdir, capsys):
    assert _run("ablation_film", data_root, workdir) == 0
    assert capsys.readouterr().out.count("done already, skipped") == 2
    assert main(["--exp", "ablation_aux", "--size", "tiny", "--workdir", str(workdir), "--dry-run",
                 "--seeds", "2", "--sweep", "train.optimizer.lr=1e-3,1e-4", "data.history=1,2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 * 2 * 2 * 2  # lr x history x arms x seeds
    assert lines[0].startswith("full@train.optimizer.lr=1e-3,data.history=1 seed 0")


@pytest.mark.parametrize("argv, message", [
    (["--exp", "ablaton_film"], "unknown experiment 'ablaton_film'; did you mean 'ablation_film'"),
    (["--exp", "ablation_film", "--set", "train.stpes=3"], "unknown config key 'train.stpes'.*did you mean 'train.steps'"),
    (["--exp", "ablation_film", "--set", "train.steps=three"], "'train.steps': 'three' is not a valid int"),
    (["--exp", "ablation_film", "--set", "loss.action=cosine"], "'loss.action': 'cosine' is not a valid Literal"),
    (["--exp", "ablation_film", "--set", "model.chunk=8"], "model.chunk' follows data.chunk"),
    (["--exp", "ablation_film", "--set", "actions.kind=identity", "--set", "loss.action=directional"],
     "needs actions.kind='compact'"),
    (["--exp", "ablation_film", "--sweep", "train.steps=1,x"], "'train.steps': 'x' is not a valid int"),
])
def test_bad_input_is_a_clear_message(argv, message, capsys):
    assert main([*argv, "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    assert re.search(message, err), err


@pytest.mark.parametrize("notebook, experiment", [
    ("analyze_losses", "ablation_film"),
    ("trainer_overfitting", "trainer_overfitting"),
    ("action_space", "action_space"),
])
def test_notebooks_execute_headlessly(notebook, experiment, data_root, workdir, monkeypatch, tmp_path):
    import nbclient
    import nbformat

    assert _run(experiment, data_root, workdir) == 0  # finished runs are skipped
    from tests.experiment_fixtures import TINY
    from vla_jax.experiment.datasets import dataset_name
    monkeypatch.setenv("VLA_RUNS", str(workdir))
    monkeypatch.setenv("VLA_EXPERIMENT", experiment)
    monkeypatch.setenv("VLA_DATASET", str(data_root / dataset_name(
        "pick", ("A",), TINY["data.episodes"], 0, TINY["data.sim_image_size"]) / "dataset"))
    monkeypatch.setenv("VLA_FIGURES", str(tmp_path))
    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "notebooks")
    nb = nbformat.read(os.path.join(folder, f"{notebook}.ipynb"), as_version=4)
    # Run where a user opens it (the notebooks folder); it writes only under VLA_RUNS / VLA_FIGURES.
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": folder}}).execute()
    images = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert images, "the notebook drew no figure"
