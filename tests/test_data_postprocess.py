"""Post-processing: resampled values against the synthetic closed forms, and the CLI's bad-input rules."""

import json

import h5py
import numpy as np
import pytest

from vla_jax.data import postprocess as pp
from vla_jax.data.labels import project_points
from vla_jax.data.recording import read_recording
from vla_jax.data.synthetic import SyntheticMotion, write_synthetic_recording
from vla_jax.data.trajectory import read_trajectory


@pytest.fixture(scope="module")
def raw_dir(tmp_path_factory):
    raw = tmp_path_factory.mktemp("raw")
    for i in range(2):
        write_synthetic_recording(raw / f"ep{i}.h5", seed=i, duration_s=2.5, image_size=24,
                                  target_cube=i, collaborator="AB"[i])
    return raw


def test_trajectory_matches_the_closed_form_streams(raw_dir):
    rec = read_recording(raw_dir / "ep0.h5")
    traj = pp.process_recording(rec, pp.PostprocessConfig())
    motion = SyntheticMotion()
    assert len(traj) >= 24 and traj.cameras == ("hand_left", "hand_right", "front", "top")
    np.testing.assert_allclose(np.diff(traj.timestamps), 0.1, atol=1e-9)
    # Position is linear in time: interpolation is exact. Rotation at constant angular velocity:
    # slerp is exact. Joints are sines sampled at ~100 Hz: linear interpolation error <= h^2/8 * 0.5.
    np.testing.assert_allclose(traj.state[:, :3], motion.position(traj.timestamps), atol=1e-6)
    np.testing.assert_allclose(traj.state[:, 3:7], motion.quaternion(traj.timestamps), atol=1e-6)
    np.testing.assert_allclose(traj.state[:, 7:], motion.joints(traj.timestamps), atol=2e-4)
    np.testing.assert_allclose(traj.action[:, :3], motion.position(traj.timestamps + 0.1), atol=1e-6)
    assert traj.prompt == "pick up the red cube" and traj.target_cube == 0 and traj.collaborator == "A"


def test_images_are_the_latest_frame_at_or_before_each_tick(raw_dir):
    rec = read_recording(raw_dir / "ep1.h5")
    traj = pp.process_recording(rec, pp.PostprocessConfig())
    cam = rec.cameras["top"]
    for t, tick in enumerate(traj.timestamps):
        expected = int(np.nonzero(cam.timestamps <= tick + 1e-9)[0][-1])
        assert traj.images["top"][t] == cam.encoded(expected)


def test_keypoints_are_the_projected_hand(raw_dir):
    rec = read_recording(raw_dir / "ep0.h5")
    traj = pp.process_recording(rec, pp.PostprocessConfig())
    hand = SyntheticMotion().hand(traj.timestamps)  # linear in time: interpolation is exact
    front = rec.cameras["front"]
    for t in (0, 7, len(traj) - 1):
        uv, _ = project_points(hand[t], front.world_from_camera[0], front.spec)
        np.testing.assert_allclose(traj.keypoints[t, 2], uv, atol=1e-5)
    assert traj.keypoints_visible[:, 2].all()
    assert ((traj.keypoints >= 0) & (traj.keypoints <= 1)).all()
    # A moving camera uses the pose of the frame shown at the tick.
    hand_cam = rec.cameras["hand_left"]
    i = int(np.nonzero(hand_cam.timestamps <= traj.timestamps[5] + 1e-9)[0][-1])
    uv, _ = project_points(hand[5], hand_cam.world_from_camera[i], hand_cam.spec)
    np.testing.assert_allclose(traj.keypoints[5, 0], uv, atol=1e-5)


def test_recording_without_hand_stream_has_no_visible_keypoints(tmp_path):
    write_synthetic_recording(tmp_path / "nohand.h5", duration_s=2.0, image_size=16, with_keypoints=False)
    traj = pp.process_recording(read_recording(tmp_path / "nohand.h5"), pp.PostprocessConfig())
    assert not traj.keypoints_visible.any() and not traj.keypoints.any()


def test_cli_writes_trajectories_and_report(raw_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert pp.main(["--raw", str(raw_dir), "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["trajectories"] == ["ep0", "ep1"] and report["skipped"] == []
    traj = read_trajectory(out / "trajectories" / "ep1.h5")
    assert traj.target_cube == 1 and report["frames"] == len(traj) + len(read_trajectory(out / "trajectories" / "ep0.h5"))
    assert "trajectories: 2" in capsys.readouterr().out


def bad_raw_folder(tmp_path, raw_dir):
    """Two good recordings plus one with duplicate timestamps and one too short for a chunk."""
    bad = tmp_path / "raw_bad"
    bad.mkdir()
    for name in ("ep0.h5", "ep1.h5"):
        (bad / name).write_bytes((raw_dir / name).read_bytes())
    write_synthetic_recording(bad / "dup.h5", duration_s=2.0, image_size=16)
    with h5py.File(bad / "dup.h5", "r+") as f:
        t = f["state/timestamps"][()]
        t[5] = t[4]
        del f["state/timestamps"]
        f["state/timestamps"] = t
    write_synthetic_recording(bad / "short.h5", duration_s=1.0, image_size=16)
    return bad


def test_on_error_fail_exits_nonzero_and_leaves_output_untouched(raw_dir, tmp_path, capsys):
    bad = bad_raw_folder(tmp_path, raw_dir)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    # Even when told to replace --out, a failed run replaces nothing.
    assert pp.main(["--raw", str(bad), "--out", str(out), "--on-error", "fail", "--replace"]) == 1
    err = capsys.readouterr().err
    assert str(bad / "dup.h5") in err and "state/timestamps" in err and "duplicate" in err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]  # temporary folder removed


def test_on_error_skip_keeps_good_files_and_reports_bad_ones(raw_dir, tmp_path):
    bad = bad_raw_folder(tmp_path, raw_dir)
    out = tmp_path / "out"
    assert pp.main(["--raw", str(bad), "--out", str(out), "--on-error", "skip"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["trajectories"] == ["ep0", "ep1"]
    skipped = {s["file"].split("/")[-1]: s for s in report["skipped"]}
    assert set(skipped) == {"dup.h5", "short.h5"}
    assert skipped["dup.h5"]["field"] == "state/timestamps"
    assert "expected at least 16" in skipped["short.h5"]["error"]
    assert sorted(p.name for p in (out / "trajectories").iterdir()) == ["ep0.h5", "ep1.h5"]


def test_empty_input_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert pp.main(["--raw", str(tmp_path / "empty"), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "empty input folder" in err and str(tmp_path / "empty") in err and "*.h5" in err
    assert not (tmp_path / "out").exists()


def test_incomplete_recording_is_rejected_unless_allowed(raw_dir, tmp_path):
    path = tmp_path / "inc.h5"
    path.write_bytes((raw_dir / "ep0.h5").read_bytes())
    with h5py.File(path, "r+") as f:
        f.attrs["complete"] = False
    with pytest.raises(pp.RecordingError, match="complete"):
        pp.process_recording(read_recording(path), pp.PostprocessConfig())
    assert len(pp.process_recording(read_recording(path), pp.PostprocessConfig(allow_incomplete=True))) > 0


def test_missing_camera_and_missing_landmarker(raw_dir, tmp_path):
    path = tmp_path / "nocam.h5"
    path.write_bytes((raw_dir / "ep0.h5").read_bytes())
    with h5py.File(path, "r+") as f:
        del f["cameras/top"]
    with pytest.raises(pp.RecordingError, match="cameras/top"):
        pp.process_recording(read_recording(path), pp.PostprocessConfig())
    with pytest.raises(FileNotFoundError, match="hand_landmarker.task"):
        pp.postprocess(raw_dir, tmp_path / "out", pp.PostprocessConfig(hand_landmarker=str(tmp_path / "none.task")))


def test_module_entry_point_reports_an_empty_folder(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "empty").mkdir()
    proc = subprocess.run([sys.executable, "-m", "vla_jax.data.postprocess", "--raw", str(tmp_path / "empty"),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True,
                          cwd=str(Path(__file__).parents[1]))
    assert proc.returncode == 1 and "empty input folder" in proc.stderr
