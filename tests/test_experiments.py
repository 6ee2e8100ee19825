"""Every registered experiment resolves and runs 2 steps at `tiny`; CLI errors are clear.

The runs use tiny datasets built from synthetic recordings (tests/experiment_fixtures.py) under
the cache names the experiments look up. An experiment whose every run is a run of another
(the single ablations, and `paper` at tiny, are parts of `ablation_all`) is run through that one.
"""

import csv
import dataclasses
import functools
import json
import os
import pathlib
import re

import jax
import pytest

from configs.arms import ARMS
from configs.sizes import SIZES
from experiments.registry import EXPERIMENTS
from experiments.run import main
from tests.experiment_fixtures import tiny_data_root
from vla_jax.config.overrides import ConfigError, to_dict
from vla_jax.experiment.config import DataConfig
from vla_jax.experiment.datasets import training_dataset
from vla_jax.experiment.runner import Launch, plan
from vla_jax.experiment.spec import resolve_run_config
from vla_jax.train.logging import read_metrics


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return tiny_data_root(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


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


# What each arm's name says it changes from `full`, as resolved config keys. Derived keys count:
# `-postproc`'s raw actions make the model's action dimension 23.
ARM_CHANGES = {
    "full": {},
    "+film": {"model.film": True},
    "-aux": {"loss.aux_weight": 0.0},
    "-postproc": {"actions.kind": "identity", "model.action_dim": 23},
    "+directional": {"loss.action": "l1+directional"},
    "+directional_literal": {"loss.action": "l1+directional_literal"},
    "+explicit_prompt": {"data.prompt": "explicit"},
    "+explicit_prompt+film": {"data.prompt": "explicit", "model.film": True},
    "train_A": {"data.heldout_collaborators": ["B", "C"]},
    "train_AB": {"data.collaborators": ["A", "B"], "data.heldout_collaborators": ["C"]},
}


def _flat(config) -> dict:
    def walk(node, prefix):
        for key, value in node.items():
            if isinstance(value, dict):
                yield from walk(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}", value
    return dict(walk(to_dict(config), ""))


@pytest.mark.parametrize("arm", ARMS.names())
def test_each_arm_differs_from_full_only_in_what_its_name_says(arm):
    experiments = [name for name in EXPERIMENTS if arm in EXPERIMENTS.get(name).arms]
    assert experiments, f"arm {arm!r} is in no experiment"
    for name in experiments:
        experiment = EXPERIMENTS.get(name)
        for size in SIZES:
            resolve = functools.partial(resolve_run_config, experiment, size=SIZES.get(size), seed=0)
            full, this = _flat(resolve(ARMS.get("full"))), _flat(resolve(ARMS.get(arm)))
            changed = {key: this[key] for key in full if key != "arm" and this[key] != full[key]}
            assert changed == ARM_CHANGES[arm], (name, size)
            assert (full["actions.kind"], full["loss.action"], full["model.film"], full["loss.aux_weight"],
                    full["data.prompt"]) == ("compact", "l1", False, 1.0, "tacit"), (name, size)


def test_the_paper_experiment_has_the_papers_hyperparameters():
    paper = plan(EXPERIMENTS.get("paper"), ARMS, SIZES, Launch())[0][1]
    assert (paper.train.batch_size, paper.train.epochs, paper.model.lora.rank, paper.model.chunk,
            paper.model.proprio_history, paper.model.head_hidden, paper.train.optimizer.lr) == (24, 20, 32, 16, 2, 1024, 3e-4)
    # The measured GPU choices: scanned + rematerialised LLM, cuDNN attention there, XLA's in the ViTs.
    assert (paper.model.llm.scan_layers, paper.model.llm.remat_policy, paper.model.llm.attention,
            paper.model.siglip.attention, paper.model.dino.attention) == (True, "nothing_saveable", "cudnn", "xla", "xla")


def test_prompts_vary_where_film_is_tested():
    configs = plan(EXPERIMENTS.get("tacit_vs_explicit"), ARMS, SIZES, Launch(size="tiny"))
    assert {config.data.task for _, config in configs} == {"pick+pass"}
    assert {(config.model.film, config.data.prompt) for _, config in configs} == {
        (False, "tacit"), (True, "tacit"), (False, "explicit"), (True, "explicit")}


@functools.cache  # asked once per pair of experiments at collection
def _runs(name):
    """The experiment's resolved tiny runs, without the experiment's name: what it trains."""
    return tuple((label, dataclasses.replace(config, experiment=""))
                 for label, config in plan(EXPERIMENTS.get(name), ARMS, SIZES, Launch(size="tiny")))


def _covered_by(name):
    """The largest other experiment of the same kind whose runs include every run of this one."""
    experiment, runs = EXPERIMENTS.get(name), _runs(name)
    covering = [other for other in EXPERIMENTS.names()
                if EXPERIMENTS.get(other).kind == experiment.kind and len(_runs(other)) > len(runs)
                and all(run in _runs(other) for run in runs)]
    return max(covering, key=lambda other: len(_runs(other)), default=None)


RUN_AT_TINY = [name for name in EXPERIMENTS.names() if _covered_by(name) is None]


def test_only_experiments_whose_runs_another_one_makes_are_left_out():
    left_out = {name: _covered_by(name) for name in EXPERIMENTS.names() if name not in RUN_AT_TINY}
    assert left_out == {name: "ablation_all" for name in
                        ("ablation_film", "ablation_aux", "ablation_postproc", "ablation_directional", "paper")}


@pytest.mark.parametrize("name", RUN_AT_TINY)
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


def test_data_dataset_names_the_folder_to_train_on(tmp_path):
    """`data.dataset` (a built or LeRobot-imported dataset folder) replaces the simulator's cache;
    a folder without stats.json is a config error naming the key."""
    (tmp_path / "imported").mkdir()
    (tmp_path / "imported" / "stats.json").write_text("{}")
    assert training_dataset(DataConfig(dataset=str(tmp_path / "imported"))) == tmp_path / "imported"
    with pytest.raises(ConfigError, match="field 'data.dataset': no stats.json"):
        training_dataset(DataConfig(dataset=str(tmp_path / "nothing")))


def test_rerun_skips_finished_runs_and_seeds_and_sweeps(data_root, workdir, capsys):
    assert _run("ablation_all", data_root, workdir) == 0
    assert capsys.readouterr().out.count("done already, skipped") == len(EXPERIMENTS.get("ablation_all").arms)
    assert main(["--exp", "ablation_aux", "--size", "tiny", "--workdir", str(workdir), "--dry-run",
                 "--seeds", "2", "--sweep", "train.optimizer.lr=1e-3,1e-4", "data.history=1,2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 * 2 * 2 * 2  # lr x history x arms x seeds
    assert lines[0].startswith("full@train.optimizer.lr=1e-3,data.history=1 seed 0")


def test_list_keys_prints_each_key_with_its_type_and_the_resolved_value(capsys):
    from configs.arms import ARMS
    from configs.sizes import SIZES
    from vla_jax.config.overrides import describe_keys
    from vla_jax.experiment.runner import Launch, plan

    argv = ["--exp", "ablation_film", "--size", "tiny", "--set", "train.steps=7"]
    assert main([*argv, "--list-keys"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "full seed 0 at size tiny:"
    rows = {line.split()[0]: line.split() for line in lines[1:] if not line.startswith("[")}
    (_, config), *_ = plan(EXPERIMENTS.get("ablation_film"), ARMS, SIZES, Launch(size="tiny", overrides={"train.steps": "7"}))
    assert list(rows) == [key for key, _, _ in describe_keys(config)]
    assert rows["train.steps"] == ["train.steps", "int", "7"]
    assert rows["loss.action"] == ["loss.action", "Literal['l1',", "'l1+directional',", "'l1+directional_literal']", "l1"]
    assert {"[data]", "[model]", "[train]", "[eval]"} <= set(lines)
    assert main(["--list-keys"]) == 0  # without --exp: the defaults
    assert "  train.steps " in capsys.readouterr().out
    for name in EXPERIMENTS:  # an analysis without training runs lists the config it reads
        assert main(["--list-keys", "--exp", name, "--size", "tiny"]) == 0
        assert capsys.readouterr().out.splitlines()[2].split() == ["experiment", "str", name]
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    assert "Config sections: data, actions, loss, model, train, eval (--list-keys for their keys)." in capsys.readouterr().out


# Every value is checked when the config is built: one line naming the key, the value and what is allowed.
OUT_OF_RANGE = [
    ("train.keep_checkpoints", "0", r"integer >= 1"),
    ("train.log_every", "0", r"integer >= 1"),
    ("train.steps", "0", r"integer >= 1"),
    ("train.batch_size", "0", ""),
    ("train.optimizer.lr", "-1e-3", r"finite number > 0"),
    ("train.optimizer.lr", "nan", ""),
    ("train.optimizer.lr", "inf", ""),
    ("train.optimizer.b1", "1.5", r"\[0, 1\)"),
    ("train.optimizer.warmup_steps", "-5", ""),
    ("actions.n_components", "0", r"\[1, 16\]"),
    ("actions.n_components", "17", ""),
    ("data.val_fraction", "1.5", r"\(0, 1\)"),
    ("data.episodes", "0", ""),
    ("data.cameras", "side", r"names from"),
]


@pytest.mark.parametrize("argv, message", [
    (["--exp", "ablaton_film"], "unknown experiment 'ablaton_film'; did you mean 'ablation_film'"),
    (["--exp", "ablation_film", "--set", "train.stpes=3"], "unknown config key 'train.stpes'.*did you mean 'train.steps'"),
    (["--exp", "ablation_film", "--set", "train.steps=three"], "'train.steps': 'three' is not a valid int"),
    (["--exp", "ablation_film", "--set", "loss.action=cosine"], "'loss.action': 'cosine' is not a valid Literal"),
    (["--exp", "ablation_film", "--set", "model.chunk=8"], "model.chunk' follows data.chunk"),
    (["--exp", "ablation_film", "--set", "actions.kind=identity", "--set", "loss.action=l1+directional"],
     "needs actions.kind='compact'"),
    (["--exp", "ablation_film", "--sweep", "train.steps=1,x"], "'train.steps': 'x' is not a valid int"),
    (["--exp", "ablation_film", "--size", "tiny", "--set", "train.accum_steps=3"],
     r"'train.batch_size': 4 is not allowed \(expected a multiple of train.accum_steps=3\)"),
    *[(["--exp", "ablation_film", "--set", f"{key}={value}"],
       f"'{re.escape(key)}': '{re.escape(value)}' is not allowed.*{allowed}")
      for key, value, allowed in OUT_OF_RANGE],
    (["--exp", "ablation_film", "--set", "data.cameras=[front,top"], r"'data.cameras': '\[front,top' is not a valid tuple"),
    (["--exp", "ablation_film", "--sweep", "data.cameras=[front,top"], r"sweep 'data.cameras': unbalanced brackets"),
    (["--exp", "ablation_film", "--sweep", "train.steps=1,2", "train.steps=3"], r"'train.steps' is given twice"),
    (["--exp", "ablation_film", "--sweep", "train.steps=1,2", "--set", "train.steps=3"], r"'train.steps' is given by both"),
    (["--exp", "ablation_film", "--seeds", "0"], r"--seeds: 0 is not allowed \(expected an integer >= 1\)"),
])
def test_bad_input_is_a_clear_message(argv, message, capsys):
    assert main([*argv, "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err  # one line, no traceback
    assert re.search(message, err), err


@pytest.mark.parametrize("flag", ["--workdir", "data.root"])
def test_an_unwritable_folder_is_a_clear_message(flag, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    where = ["--workdir", str(blocker / "runs")] if flag == "--workdir" else [
        "--workdir", str(tmp_path / "runs"), "--set", f"data.root={blocker / 'data'}"]
    assert main(["--exp", "ablation_film", "--size", "tiny", *where]) in (1, 2)
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert str(blocker) in err and "Not a directory" in err, err


@pytest.mark.parametrize("notebook, experiment", [
    ("analyze_losses", "ablation_all"),
    ("trainer_overfitting", "trainer_overfitting"),
    ("action_space", "action_space"),
])
def test_notebooks_execute_headlessly(notebook, experiment, data_root, workdir, monkeypatch, tmp_path):
    import nbclient
    import nbformat

    assert _run(experiment, data_root, workdir) == 0  # finished runs are skipped
    from tests.experiment_fixtures import TINY
    from vla_jax.experiment.config import DataConfig
    from vla_jax.experiment.datasets import build_name, dataset_name
    monkeypatch.setenv("VLA_RUNS", str(workdir))
    monkeypatch.setenv("VLA_EXPERIMENT", experiment)
    monkeypatch.setenv("VLA_DATASET", str(data_root / dataset_name(
        "pick", ("A",), TINY["data.episodes"], 0, TINY["data.sim_image_size"])
        / build_name(DataConfig.val_fraction, TINY["data.chunk"])))
    monkeypatch.setenv("VLA_FIGURES", str(tmp_path))
    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments", "notebooks")
    nb = nbformat.read(os.path.join(folder, f"{notebook}.ipynb"), as_version=4)
    # Run where a user opens it (the notebooks folder); it writes only under VLA_RUNS / VLA_FIGURES.
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": folder}}).execute()
    images = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert images, "the notebook drew no figure"


def test_data_image_size_sets_both_towers_and_dart_noise_names_the_dataset():
    from vla_jax.experiment.datasets import dataset_name

    (_, config), = plan(EXPERIMENTS.get("recipe"), ARMS, SIZES, Launch(overrides={"data.image_size": "64"}))
    assert config.size == "study" and config.model.siglip.image_size == config.model.dino.image_size == 64
    assert config.model.siglip.num_patches == (64 // config.model.siglip.patch) ** 2
    clean, dart = dataset_name("pick", ("A",), 80, 0, 64), dataset_name("pick", ("A",), 80, 0, 64, dart_noise=0.01)
    assert dart == clean + "-dart0.01"
