"""A run killed at any moment finishes with `--resume` and ends with the files of an uninterrupted
run of the same seed; resuming with another config is refused (issue 38, cases 2, 3 and 4).

The kills are real: `experiments/run.py`'s `main` in a subprocess that sends itself SIGKILL at a
chosen point (between checkpoints, after the final checkpoint before `offline.json`, and inside
the closed-loop evaluation), the same run directory resumed after each. The tiny `paper`
experiment (one arm, one collaborator) trains 4 steps with a checkpoint every 2 and rolls out one
world for 2 control steps.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from jax.experimental.compilation_cache import compilation_cache

from experiments.run import main
from tests.experiment_fixtures import TINY, write_tiny_dataset
from vla_jax.train.checkpoint import Checkpointer
from vla_jax.train.logging import read_metrics

REPO = Path(__file__).resolve().parent.parent
RUN = Path("paper") / "full" / "seed_0"

# The kill points. Each patches one function of the run so that the process SIGKILLs itself there.
KILLS = {
    # At the start of step 3, once checkpoint 2 (saved in the background) is complete.
    "between_checkpoints": """
        from vla_jax.train import checkpoint
        real_poll = checkpoint.Checkpointer.poll
        def poll(self):
            if self._pending == 2:
                self.wait()
                die()
            real_poll(self)
        checkpoint.Checkpointer.poll = poll
    """,
    # The final checkpoint written, the offline evaluation computed but not yet in offline.json.
    "after_final_checkpoint": """
        from vla_jax.experiment import task
        real_write = task.write_evaluation
        def write_evaluation(run_dir, name, metrics):
            if name == "offline":
                die()
            return real_write(run_dir, name, metrics)
        task.write_evaluation = write_evaluation
    """,
    # The trained policy's episodes rolled out, closed_loop.json not written, no baselines yet.
    "during_closed_loop": """
        from vla_jax.eval import closed_loop
        real_evaluate = closed_loop.evaluate
        def evaluate(*args, **kwargs):
            result = real_evaluate(*args, **kwargs)
            die()
        closed_loop.evaluate = evaluate
    """,
}


def _argv(data_root, workdir, *extra):
    return ["--exp", "paper", "--size", "tiny", "--workdir", str(workdir), "--set", f"data.root={data_root}",
            "--set", "train.steps=4", "--set", "eval.closed_loop.n_worlds=1",
            "--set", "eval.closed_loop.rollout.max_steps=2", *extra]


def _killed_run(point, argv, cache):
    script = "\n".join([
        "import os, signal, sys",
        f"sys.path.insert(0, {str(REPO)!r})",
        "import jax",
        f"jax.config.update('jax_compilation_cache_dir', {cache!r})",
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)",
        "def die():",
        "    os.kill(os.getpid(), signal.SIGKILL)",
        textwrap.dedent(KILLS[point]),
        "from experiments.run import main",
        f"sys.exit(main({argv!r}))",
    ])
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=1800)
    assert done.returncode == -signal.SIGKILL, done.stderr[-3000:]


def _files(exp_dir):
    """Relative paths of everything a run leaves, but TensorBoard's event files (named by host and
    time), orbax's array files (random names; `_arrays` compares their content) and the resumed
    run's record of its allowed config change."""
    found = set()
    for root, _, names in os.walk(exp_dir):
        for name in names:
            relative = os.path.relpath(os.path.join(root, name), exp_dir)
            if not ("tensorboard" in relative or f"{os.sep}state{os.sep}" in relative
                    or relative.endswith("config_changes.jsonl")):
                found.add(relative)
    return found


def _arrays(step_dir):
    return jax.tree.leaves(ocp.PyTreeCheckpointer().restore(os.fspath(step_dir / "state")))


def _metrics(run_dir):
    return [{k: v for k, v in record.items() if k != "time"} for record in read_metrics(run_dir)]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    directory = str(tmp_path_factory.mktemp("jax_cache"))
    previous = jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    compilation_cache.reset_cache()
    yield directory
    jax.config.update("jax_compilation_cache_dir", previous[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", previous[1])
    compilation_cache.reset_cache()


def test_a_run_killed_at_every_stage_resumes_to_the_uninterrupted_files(tmp_path, cache, capsys):
    data_root = tmp_path / "data"
    write_tiny_dataset(data_root, "A", TINY["data.episodes"], 0)
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    assert main(_argv(data_root, reference)) == 0
    run = killed / RUN

    _killed_run("between_checkpoints", _argv(data_root, killed), cache)
    assert Checkpointer(run / "checkpoints").all_steps() == [2] and not (run / "evaluation").exists()
    recorded = (run / "config.json").read_text()
    # Case 4: a resume with another learning rate is refused, naming the key and both values.
    capsys.readouterr()
    assert main(_argv(data_root, killed, "--resume", "--set", "train.optimizer.lr=0.5")) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert "differs from the run's config.json in train.optimizer.lr: 0.0003 -> 0.5" in errors[0], err
    assert "--allow-change train.optimizer.lr" in errors[0] and (run / "config.json").read_text() == recorded

    # Case 2: killed after the final checkpoint, before offline.json.
    _killed_run("after_final_checkpoint", _argv(data_root, killed, "--resume"), cache)
    assert Checkpointer(run / "checkpoints").all_steps() == [2, 4] and not (run / "evaluation" / "offline.json").exists()

    # Case 3: killed inside the closed-loop evaluation; the run is not "done already".
    _killed_run("during_closed_loop", _argv(data_root, killed, "--resume"), cache)
    assert (run / "evaluation" / "offline.json").exists() and not (run / "evaluation" / "closed_loop.json").exists()
    assert not (killed / "paper" / "baselines.json").exists()

    # Finished with --resume, one key allowed to change (it does not change what is computed).
    capsys.readouterr()
    assert main(_argv(data_root, killed, "--resume", "--allow-change", "train.keep_checkpoints",
                      "--set", "train.keep_checkpoints=5")) == 0
    assert "done already" not in capsys.readouterr().out
    changes = [json.loads(line) for line in (run / "config_changes.jsonl").read_text().splitlines()]
    assert changes == [{"from_step": 4, "changes": {"train.keep_checkpoints": {"before": 3, "after": 5}}}]
    assert json.loads((run / "config.json").read_text()) == {
        **json.loads(recorded), "train": {**json.loads(recorded)["train"], "keep_checkpoints": 5}}

    # The same files as the uninterrupted run; evaluations, baselines and the table byte for byte.
    assert _files(killed) == _files(reference)
    for name in ("full/seed_0/evaluation/offline.json", "full/seed_0/evaluation/closed_loop.json",
                 "baselines.json", "results.csv"):
        assert (killed / "paper" / name).read_bytes() == (reference / "paper" / name).read_bytes(), name
    assert _metrics(run) == _metrics(reference / RUN)
    for step in (2, 4):
        ours, theirs = (_arrays(base / RUN / "checkpoints" / str(step)) for base in (killed, reference))
        assert len(ours) == len(theirs) > 0
        for a, b in zip(ours, theirs):
            np.testing.assert_array_equal(a, b)
        assert (Checkpointer(run / "checkpoints").restore_meta(step)
                == Checkpointer(reference / RUN / "checkpoints").restore_meta(step))
