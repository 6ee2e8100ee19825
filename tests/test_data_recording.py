"""Raw HDF5 recordings: Recorder round trip, crash behaviour, and every kind of bad input."""

import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from vla_jax.data.recording import (CameraSpec, Recorder, RecordingError, RecordingMeta, decode_jpeg,
                                    read_recording)
from vla_jax.data.synthetic import write_synthetic_recording


def small_meta(cameras=("front", "hand_left")):
    specs = tuple(CameraSpec(name, 16, 12, 20.0, 20.0, 8.0, 6.0, None if name.startswith("hand") else np.eye(4))
                  for name in cameras)
    return RecordingMeta(task="pick", prompt="pick up the red cube", target_cube=0, collaborator="A",
                         cameras=specs, extra={"seed": 7, "outcome": "success"})


def record(path, n=5, **kwargs):
    image = np.zeros((12, 16, 3), np.uint8)
    image[:, :8] = (200, 30, 30)  # left half red: checks the RGB (not BGR) convention
    with Recorder(path, small_meta(), **kwargs) as rec:
        for i in range(n):
            t = 0.1 * i
            rec.add_frame("front", t, image)
            rec.add_frame("hand_left", t, image, world_from_camera=np.eye(4) * (1 + i))
            rec.add_state(t, [i, 0, 0], [1, 0, 0, 0], np.full(16, i))
            rec.add_action(t, np.r_[[i, 1, 2], [0, 1, 0, 0], np.zeros(16)])
            rec.add_hand_keypoints(t, np.full((21, 3), i))
    return image


def test_round_trip(tmp_path):
    image = record(tmp_path / "r.h5")
    rec = read_recording(tmp_path / "r.h5")
    assert rec.complete
    assert rec.meta.prompt == "pick up the red cube" and rec.meta.target_cube == 0
    assert rec.meta.extra == {"seed": 7, "outcome": "success"}
    assert [c.name for c in rec.meta.cameras] == ["hand_left", "front"]  # canonical order
    np.testing.assert_allclose(rec.state_t, 0.1 * np.arange(5))
    np.testing.assert_allclose(rec.state[:, 0], np.arange(5))
    np.testing.assert_allclose(rec.state[:, 3:7], [[1, 0, 0, 0]] * 5)
    np.testing.assert_allclose(rec.action[:, 3:7], [[0, 1, 0, 0]] * 5)
    np.testing.assert_allclose(rec.keypoints[3], np.full((21, 3), 3))
    front = rec.cameras["front"]
    assert len(front.timestamps) == 5
    decoded = front.decode(4).astype(int)  # JPEG is lossy, most of all at the colour edge
    assert np.abs(decoded - image).mean() < 4
    assert np.abs(decoded[6, 2] - [200, 30, 30]).max() <= 6 and np.abs(decoded[6, 13]).max() <= 6
    np.testing.assert_allclose(rec.cameras["hand_left"].world_from_camera[2], np.eye(4) * 3)
    np.testing.assert_allclose(front.world_from_camera[0], np.eye(4))


def test_exception_leaves_file_incomplete(tmp_path):
    with pytest.raises(KeyError):
        with Recorder(tmp_path / "r.h5", small_meta()) as rec:
            rec.add_state(0.0, [0, 0, 0], [1, 0, 0, 0], np.zeros(16))
            raise KeyError("operator stopped")
    with h5py.File(tmp_path / "r.h5") as f:
        assert not f.attrs["complete"]


def test_crash_is_readable_up_to_last_flush(tmp_path):
    # A separate process that dies without closing the file (no atexit, no flush on exit).
    script = textwrap.dedent(f"""
        import os, numpy as np
        from vla_jax.data.recording import Recorder, RecordingMeta, CameraSpec
        meta = RecordingMeta("pick", "p", 1, "B", (CameraSpec("top", 8, 8, 5., 5., 4., 4., np.eye(4)),))
        rec = Recorder({str(tmp_path / 'crash.h5')!r}, meta, flush_every_s=1e9).__enter__()
        for i in range(6):
            rec.add_state(0.1 * i, [i, 0, 0], [1, 0, 0, 0], np.zeros(16))
            rec.add_action(0.1 * i, np.r_[0, 0, 0, 1, 0, 0, 0, np.zeros(16)])
            rec.add_frame("top", 0.1 * i, np.full((8, 8, 3), 9, np.uint8))
        rec.flush()
        rec.add_state(0.7, [7, 0, 0], [1, 0, 0, 0], np.zeros(16))  # never flushed
        os._exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=str(__import__("pathlib").Path(__file__).parents[1]))
    assert proc.returncode == 3
    rec = read_recording(tmp_path / "crash.h5")
    assert not rec.complete
    np.testing.assert_allclose(rec.state[:, 0], np.arange(6))
    assert len(rec.cameras["top"].timestamps) == 6


def test_recorder_rejects_wrong_image_and_missing_pose(tmp_path):
    with Recorder(tmp_path / "r.h5", small_meta()) as rec:
        with pytest.raises(ValueError, match=r"front.*\(12, 16, 3\)"):
            rec.add_frame("front", 0.0, np.zeros((16, 12, 3), np.uint8))
        with pytest.raises(ValueError, match="hand_left.*world_from_camera"):
            rec.add_frame("hand_left", 0.0, np.zeros((12, 16, 3), np.uint8))
        with pytest.raises(ValueError, match="not declared"):
            rec.add_frame("top", 0.0, np.zeros((12, 16, 3), np.uint8))


def expect_error(path, field, *fragments):
    with pytest.raises(RecordingError) as info:
        read_recording(path)
    message = str(info.value)
    assert str(path) in message and field in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_truncated_file(tmp_path):
    write_synthetic_recording(tmp_path / "r.h5", duration_s=1.0, image_size=16)
    data = (tmp_path / "r.h5").read_bytes()
    (tmp_path / "r.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError) as info:
        read_recording(tmp_path / "r.h5")
    assert str(tmp_path / "r.h5") in str(info.value)


def test_corrupt_file(tmp_path):
    (tmp_path / "r.h5").write_bytes(b"this is not an HDF5 file" * 100)
    expect_error(tmp_path / "r.h5", "<file>", "not a readable HDF5 file")


def edit(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)


@pytest.mark.parametrize("attribute", ["task", "prompt", "target_cube", "collaborator", "complete"])
def test_missing_attribute(tmp_path, attribute):
    record(tmp_path / "r.h5")
    edit(tmp_path / "r.h5", lambda f: f.attrs.__delitem__(attribute))
    expect_error(tmp_path / "r.h5", attribute, "missing file attribute")


def test_missing_camera_attribute(tmp_path):
    record(tmp_path / "r.h5")
    edit(tmp_path / "r.h5", lambda f: f["cameras/front"].attrs.__delitem__("fx"))
    expect_error(tmp_path / "r.h5", "cameras/front@fx", "positive number")


@pytest.mark.parametrize("stream", ["state", "action", "cameras"])
def test_missing_stream(tmp_path, stream):
    record(tmp_path / "r.h5")
    edit(tmp_path / "r.h5", lambda f: f.__delitem__(stream))
    expect_error(tmp_path / "r.h5", stream, "missing stream")


def test_missing_field(tmp_path):
    record(tmp_path / "r.h5")
    edit(tmp_path / "r.h5", lambda f: f.__delitem__("state/hand_joints"))
    expect_error(tmp_path / "r.h5", "state/hand_joints", "missing dataset", "[n, 16]")


def set_data(f, key, values):
    del f[key]
    f[key] = values


@pytest.mark.parametrize("times,kind", [([0.0, 0.1, 0.1, 0.3, 0.4], "duplicate"),
                                        ([0.0, 0.2, 0.1, 0.3, 0.4], "non-monotonic")])
def test_bad_timestamps(tmp_path, times, kind):
    record(tmp_path / "r.h5")
    edit(tmp_path / "r.h5", lambda f: set_data(f, "action/timestamps", np.array(times)))
    expect_error(tmp_path / "r.h5", "action/timestamps", kind, "strictly increasing")


def test_nan_in_stream(tmp_path):
    record(tmp_path / "r.h5")

    def poison(f):
        pos = f["state/ee_pos"][()]
        pos[3, 1] = np.nan
        set_data(f, "state/ee_pos", pos)

    edit(tmp_path / "r.h5", poison)
    expect_error(tmp_path / "r.h5", "state/ee_pos", "sample 3", "finite")


def test_unknown_schema_version(tmp_path):
    record(tmp_path / "r.h5")
    edit(tmp_path / "r.h5", lambda f: f.attrs.__setitem__("schema_version", 99))
    expect_error(tmp_path / "r.h5", "schema_version", "unknown schema version 99")


def test_bad_target_cube_and_quaternion(tmp_path):
    record(tmp_path / "r.h5")
    edit(tmp_path / "r.h5", lambda f: f.attrs.__setitem__("target_cube", 5))
    expect_error(tmp_path / "r.h5", "target_cube", "0 (red), 1 (blue) or -1")
    record(tmp_path / "q.h5")
    edit(tmp_path / "q.h5", lambda f: set_data(f, "state/ee_quat", np.tile([2.0, 0, 0, 0], (5, 1))))
    expect_error(tmp_path / "q.h5", "state/ee_quat", "unit")


def test_jpeg_decoding_is_rgb():
    from vla_jax.data.recording import encode_jpeg

    image = np.zeros((16, 16, 3), np.uint8)
    image[..., 0] = 250
    decoded = decode_jpeg(encode_jpeg(image))
    assert decoded[..., 0].min() > 240 and decoded[..., 2].max() < 10


def test_recorder_rejects_bad_meta_and_use_outside_with(tmp_path):
    meta = small_meta()
    with pytest.raises(ValueError, match="target_cube"):
        Recorder(tmp_path / "r.h5", RecordingMeta("pick", "p", 2, "A", meta.cameras))
    with pytest.raises(ValueError, match="unknown camera"):
        Recorder(tmp_path / "r.h5", RecordingMeta("pick", "p", 0, "A", (CameraSpec("side", 4, 4, 1., 1., 2., 2., np.eye(4)),)))
    with pytest.raises(RuntimeError, match="outside"):
        Recorder(tmp_path / "r.h5", meta).add_state(0.0, [0, 0, 0], [1, 0, 0, 0], np.zeros(16))
