"""Datasets are whole or absent and every bad recording is reported (issue 38, cases 7-10).

The cache is keyed by every field that changes its content; post-processing and the build refuse
to write over a dataset unless told to replace it, and then replace it only once the new one is
complete; a build killed inside its commit leaves no folder that looks built; under
`--on-error skip` every per-file error skips that file; a killed run's staging folder is cleared
by the next run. The kills are real: a subprocess signals itself at a chosen point of the run.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from vla_jax.data import postprocess as pp
from vla_jax.data.build import main as build_main
from vla_jax.data.dataset import read_episodes, split_trajectories
from vla_jax.data.stats import read_stats
from vla_jax.data.synthetic import write_synthetic_recording
from vla_jax.experiment.config import DataConfig
from vla_jax.experiment.datasets import PROCESSED, build_name, dataset_name, ensure_dataset, training_dataset

ROOT = Path(__file__).parents[1]
EPISODES = 4

# What these tests check is which split and chunk each build is asked for, where it is written and
# what survives a refusal or a kill, not the statistics' values (tests/test_data_loader.py checks
# those): a stand-in keeps the split and chunk and skips the per-shape JAX compilations that make a
# real `compute_stats` take tens of seconds on a loaded CPU. The same code patches the subprocesses.
FAST_STATS = """
from vla_jax.data.stats import REQUIRED_KEYS, STATS_VERSION

def fast_stats(trajectories, split, chunk=16):
    counts = {"trajectories": len(trajectories), "frames": sum(len(t.state) for t in trajectories)}
    return {key: {} for key in REQUIRED_KEYS} | {"version": STATS_VERSION, "split": split, "chunk": chunk,
                                                  "counts": counts}
"""


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    folder = tmp_path_factory.mktemp("raw")
    for i in range(EPISODES):
        write_synthetic_recording(folder / f"ep{i}.h5", seed=i, duration_s=2.0, image_size=16, target_cube=i % 2)
    return folder


@pytest.fixture
def fast_stats(monkeypatch):
    import vla_jax.data.build

    namespace = {}
    exec(FAST_STATS, namespace)
    monkeypatch.setattr(vla_jax.data.build, "compute_stats", namespace["fast_stats"])


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_case7_the_cache_is_keyed_by_split_and_chunk(raw, tmp_path, fast_stats, monkeypatch):
    import vla_jax.data.build

    final = tmp_path / dataset_name("pick", ("A",), EPISODES, 0, 16)
    pp.postprocess(raw, final / PROCESSED)  # a cached simulation: no simulator runs below
    real_build_tfds, written = vla_jax.data.build.build_tfds, []
    monkeypatch.setattr(vla_jax.data.build, "build_tfds", lambda paths, cameras, data_dir, *rest: written.append(
        {split: [p.stem for p in files] for split, files in paths.items()}) or real_build_tfds(paths, cameras, data_dir, *rest))
    requests = ((0.25, 4), (0.5, 4), (0.25, 8))
    for val_fraction, chunk in requests:
        folder = ensure_dataset(tmp_path, "pick", ("A",), EPISODES, 0, val_fraction, chunk, image_size=16)
        assert folder == final / build_name(val_fraction, chunk)
        stats = read_stats(folder)
        assert stats["split"]["val_fraction"] == val_fraction and stats["chunk"] == chunk
        expected = split_trajectories([f"ep{i}" for i in range(EPISODES)], val_fraction, 0)
        assert {k: stats["split"][k] for k in ("train", "val")} == expected
        assert written[-1] == {k: v for k, v in expected.items() if v}  # the TFDS splits are the same split
        assert [e.trajectory_id for e in read_episodes(folder, "val")] == expected["val"]
    assert len(written) == 3 and written[0] != written[1]
    # Asked again, each is reused as it is (no fourth build); a run's config names the folder it reads.
    before = _tree(final / build_name(0.5, 4))
    config = DataConfig(root=str(tmp_path), episodes=EPISODES, sim_image_size=16, val_fraction=0.5, chunk=4)
    assert training_dataset(config) == final / build_name(0.5, 4) and _tree(final / build_name(0.5, 4)) == before
    assert len(written) == 3
    assert sorted(p.name for p in final.iterdir()) == sorted([PROCESSED] + [build_name(v, c) for v, c in requests])


def test_case8_postprocessing_into_a_built_dataset_is_refused_unless_replaced(raw, tmp_path, fast_stats, capsys):
    out = tmp_path / "ds"
    assert pp.main(["--raw", str(raw), "--out", str(out)]) == 0
    assert build_main(["--processed", str(out), "--val-fraction", "0.25"]) == 0
    before = _tree(out)
    capsys.readouterr()
    few = tmp_path / "few"
    few.mkdir()
    for name in ("ep0.h5", "ep1.h5"):
        (few / name).write_bytes((raw / name).read_bytes())

    assert pp.main(["--raw", str(few), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{out}: field '--out': the folder is not empty" in err and "--replace" in err and err.count("\n") == 2
    assert _tree(out) == before and _leftovers(tmp_path) == []

    assert pp.main(["--raw", str(few), "--out", str(out), "--replace"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["trajectories"] == ["ep0", "ep1"] and report["raw"] == [str(few)]
    # The new folder is what this run wrote, nothing else: no stale tfds/ or stats.json beside it.
    assert sorted(p.name for p in out.iterdir()) == ["report.json", "trajectories"]
    assert sorted(p.name for p in (out / "trajectories").iterdir()) == ["ep0.h5", "ep1.h5"]
    assert _leftovers(tmp_path) == []

    # The build likewise: refused over a built dataset, rebuilt with --replace.
    assert build_main(["--processed", str(out), "--val-fraction", "0.5"]) == 0
    assert build_main(["--processed", str(out), "--val-fraction", "0.0"]) == 1
    assert "already built there" in capsys.readouterr().err
    assert read_stats(out)["split"]["val"] == split_trajectories(["ep0", "ep1"], 0.5, 0)["val"]
    assert build_main(["--processed", str(out), "--val-fraction", "0.0", "--replace"]) == 0
    assert read_stats(out)["split"]["val"] == [] and [e.trajectory_id for e in read_episodes(out, "train")] == ["ep0", "ep1"]
    assert _leftovers(tmp_path) == []


def _run_until_signal(tmp_path: Path, patch: str, module: str, argv: list[str]) -> subprocess.CompletedProcess:
    """Run `module`'s CLI in a subprocess after `patch` (code that wraps one function so that the
    process signals itself at the chosen point)."""
    script = tmp_path / "signalled.py"
    # The module run as __main__ imports compute_stats afresh from vla_jax.data.stats.
    stand_in = FAST_STATS + "import vla_jax.data.stats\nvla_jax.data.stats.compute_stats = fast_stats\n" \
        if module == "vla_jax.data.build" else ""
    script.write_text(stand_in + textwrap.dedent(patch) + textwrap.dedent(f"""
        import runpy
        sys.argv = [{module!r}, *{argv!r}]
        runpy.run_module({module!r}, run_name="__main__")  # as `python -m {module}` runs it
    """))
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=str(ROOT),
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)


KILL_BETWEEN_TFDS_AND_STATS = """
    import os, signal, sys
    from pathlib import Path
    real_replace = os.replace
    def replace(src, dst):
        if Path(src).name == Path(dst).name == "stats.json":  # the commit's last move
            os.kill(os.getpid(), signal.SIGKILL)
        return real_replace(src, dst)
    os.replace = replace
"""


def test_case9_a_build_killed_inside_its_commit_leaves_no_dataset_and_is_rebuilt(raw, tmp_path, fast_stats, capsys):
    out = tmp_path / "ds"
    pp.postprocess(raw, out)
    proc = _run_until_signal(tmp_path, KILL_BETWEEN_TFDS_AND_STATS, "vla_jax.data.build", ["--processed", str(out)])
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert (out / "tfds").is_dir() and not (out / "stats.json").exists()  # killed between the two moves
    # Without its completion marker the folder is not a dataset to any reader.
    with pytest.raises(FileNotFoundError, match="stats.json': missing, so this is not a finished dataset"):
        read_episodes(out, "train")
    with pytest.raises(FileNotFoundError, match="stats.json"):
        read_stats(out)
    assert [p for p in tmp_path.iterdir() if p.name.startswith(".ds.tmp-")]  # what SIGKILL leaves
    # Rebuilding is not refused: the unfinished tfds/ is replaced and the dead run's staging cleared.
    assert build_main(["--processed", str(out), "--val-fraction", "0.25"]) == 0
    assert "left by an interrupted run" in capsys.readouterr().err
    assert len(read_episodes(out, "train")) == EPISODES - 1 and _leftovers(tmp_path) == []


def _edit(path: Path, fn) -> None:
    with h5py.File(path, "r+") as f:
        fn(f)


def _replace_data(f, key, values):
    del f[key]
    f[key] = values


def _break_jpegs(f):
    pool = f["cameras/front/jpeg"][()]
    ends = f["cameras/front/jpeg_end"][()]
    pool[ends[2]:ends[12]] = 0  # frames 3..12: some of them are the frames shown at a tick
    _replace_data(f, "cameras/front/jpeg", pool)


BAD_FILES = {
    "schema_version='one'": (lambda f: f.attrs.__setitem__("schema_version", "one"), "schema_version",
                              "expected a scalar of type int, got str 'one'"),
    "target_cube='red'": (lambda f: f.attrs.__setitem__("target_cube", "red"), "target_cube", "got str 'red'"),
    "target_cube=0.5": (lambda f: f.attrs.__setitem__("target_cube", 0.5), "target_cube", "expected an int, got 0.5"),
    "camera width='wide'": (lambda f: f["cameras/front"].attrs.__setitem__("width", "wide"), "cameras/front@width",
                            "got str 'wide'"),
    "string-typed stream": (lambda f: _replace_data(f, "state/timestamps", np.array([b"%d" % i for i in range(len(
        f["state/timestamps"]))])), "state/timestamps", "expected real numbers (float or int), got dtype |S"),
    "complex-valued joints": (lambda f: _replace_data(f, "state/hand_joints", f["state/hand_joints"][()] * (1 + 1j)),
                              "state/hand_joints", "got dtype complex128"),
    "undecodable JPEG": (_break_jpegs, "cameras/front/jpeg", "not a decodable JPEG image"),
    "frames unlike the declared size": (lambda f: f["cameras/top"].attrs.__setitem__("width", 32), "cameras/top/jpeg",
                                        "is 16x16 pixels; expected the declared 32x16"),
}


@pytest.mark.parametrize("name", list(BAD_FILES))
def test_case10_under_skip_any_per_file_error_skips_that_file(raw, tmp_path, name, capsys):
    edit, field, fragment = BAD_FILES[name]
    folder = tmp_path / "raw"
    folder.mkdir()
    for i in (0, 1):
        (folder / f"ep{i}.h5").write_bytes((raw / f"ep{i}.h5").read_bytes())
    _edit(folder / "ep1.h5", edit)
    out = tmp_path / "out"
    assert pp.main(["--raw", str(folder), "--out", str(out), "--on-error", "skip"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["trajectories"] == ["ep0"] and len(report["skipped"]) == 1, report
    skipped = report["skipped"][0]
    assert skipped["file"] == str(folder / "ep1.h5") and skipped["field"] == field, skipped
    assert fragment in skipped["error"], skipped["error"]
    if name == "undecodable JPEG":
        assert int(skipped["error"].split("frame ")[1].split(":")[0]) in range(3, 13)
    # Under fail the same file is a one-line error naming file and field, and nothing is written.
    capsys.readouterr()
    assert pp.main(["--raw", str(folder), "--out", str(tmp_path / "out2")]) == 1
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error: ")]  # past tqdm's
    assert len(errors) == 1 and errors[0].startswith(f"error: {folder / 'ep1.h5'}: field '{field}'"), errors
    assert not (tmp_path / "out2").exists()


def test_case10_a_bad_jpeg_in_a_trajectory_fails_the_build_naming_file_camera_and_frame(raw, tmp_path, capsys):
    out = tmp_path / "ds"
    pp.postprocess(raw, out)
    path = out / "trajectories" / "ep2.h5"
    _edit(path, lambda f: f["images/top/jpeg"].__setitem__(slice(0, 64), 0))  # frame 0's header
    assert build_main(["--processed", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"{path}: field 'images/top/jpeg': frame 0: not a decodable JPEG image" in err, err
    assert not (out / "stats.json").exists() and not (out / "tfds").exists() and _leftovers(tmp_path) == []


def _signal_on_second_trajectory(sig: str) -> str:
    return f"""
    import os, signal, sys
    import vla_jax.data.trajectory as target  # where the module run as __main__ imports it from
    real_write, calls = target.write_trajectory, []
    def write_trajectory(*args):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.{sig})
        return real_write(*args)
    target.write_trajectory = write_trajectory
"""


def test_case10_a_killed_postprocessing_leaves_nothing_the_next_run_keeps(raw, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["--raw", str(raw), "--out", str(out)]
    # SIGTERM (a plain `kill`): the run exits and removes its own staging folder.
    proc = _run_until_signal(tmp_path, _signal_on_second_trajectory("SIGTERM"), "vla_jax.data.postprocess", argv)
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr
    assert not out.exists() and _leftovers(tmp_path) == []
    # SIGKILL cannot be caught: the staging folder stays, and the next run to --out clears it.
    proc = _run_until_signal(tmp_path, _signal_on_second_trajectory("SIGKILL"), "vla_jax.data.postprocess", argv)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    left = _leftovers(tmp_path)
    assert not out.exists() and len(left) == 1 and left[0].startswith(".out.tmp-")
    assert pp.main(argv) == 0
    assert f"{left[0]}: removed (left by an interrupted run, process " in capsys.readouterr().err
    assert _leftovers(tmp_path) == [] and json.loads((out / "report.json").read_text())["trajectories"] == [
        f"ep{i}" for i in range(EPISODES)]
