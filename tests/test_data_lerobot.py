"""LeRobot v3.0 export and import: the layout LeRobot reads, a round trip that keeps every number,
and an AV1 dataset of another lab's layout imported through a mapping."""

import json
import re

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vla_jax.data import postprocess as pp
from vla_jax.data.build import build_dataset
from vla_jax.data.dataset import SPLITS, read_episodes
from vla_jax.data.lerobot import layout as L
from vla_jax.data.lerobot.__main__ import main
from vla_jax.data.lerobot.export import feature_stats
from vla_jax.data.recording import decode_jpeg
from vla_jax.data.synthetic import write_synthetic_recording
from vla_jax.data.trajectory import read_trajectory
from vla_jax.rig import CAMERAS

IMAGE = 24


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    for i in range(2):
        write_synthetic_recording(root / "raw" / f"ep{i}.h5", seed=i, duration_s=1.8 + 0.3 * i, image_size=IMAGE,
                                  task=("pick", "pass")[i], target_cube=(1, -1)[i], collaborator="AB"[i])
    pp.postprocess(root / "raw", root / "ds")
    build_dataset(root / "ds", val_fraction=0.5, seed=1)
    assert main(["export", "--dataset", str(root / "ds"), "--out", str(root / "lerobot")]) == 0
    return root


def _all_episodes(dataset):
    return {e.trajectory_id: e for split in SPLITS for e in read_episodes(dataset, split)}


def test_export_follows_lerobots_v3_layout(exported):
    out, episodes = exported / "lerobot", _all_episodes(exported / "ds")
    info = json.loads((out / L.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    n_frames = sum(len(e) for e in episodes.values())
    assert (info["total_episodes"], info["total_frames"]) == (2, n_frames)
    assert info["splits"] == {"train": "0:1", "val": "1:2"}
    assert info["features"][L.STATE_KEY] == {"dtype": "float32", "shape": [23], "names": list(L.RAW_NAMES)}
    assert info["features"]["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    for camera in CAMERAS:
        key = L.IMAGE_PREFIX + camera
        assert info["features"][key]["shape"] == [IMAGE, IMAGE, 3] and info["features"][key]["dtype"] == "video"
        with av.open(str(out / f"videos/{key}/chunk-000/file-000.mp4")) as video:
            stream = video.streams.video[0]
            assert (stream.codec_context.name, stream.frames) == ("h264", n_frames)

    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.schema.field(L.STATE_KEY).type == pa.list_(pa.float32(), 23)  # datasets.Sequence(length=23)
    assert data.schema.field("index").type == pa.int64() and data.schema.field("timestamp").type == pa.float32()
    np.testing.assert_array_equal(data["index"].to_numpy(), np.arange(n_frames))
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    tasks = pq.read_table(out / L.TASKS_PATH).to_pylist()
    assert json.loads(pq.read_schema(out / L.TASKS_PATH).metadata[b"pandas"])["index_columns"] == ["task"]
    start, key = 0, L.IMAGE_PREFIX + "front"
    for row in rows:  # episodes back to back in the data file and in each video, frame k at k / fps
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (start, start + row["length"])
        np.testing.assert_allclose([row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"]],
                                   [start / 10, (start + row["length"]) / 10])
        episode = episodes[row["vla_jax/trajectory_id"]]
        assert row["tasks"] == [episode.prompt] and row["length"] == len(episode)
        assert tasks[data["task_index"][start].as_py()]["task"] == episode.prompt
        np.testing.assert_allclose(row[f"stats/{L.STATE_KEY}/mean"], episode.state.mean(0), rtol=1e-6, atol=1e-7)
        start += row["length"]

    stats = json.loads((out / L.STATS_PATH).read_text())
    state = np.concatenate([episodes[r["vla_jax/trajectory_id"]].state for r in rows]).astype(np.float64)
    np.testing.assert_allclose(stats[L.STATE_KEY]["mean"], state.mean(0), rtol=1e-9)
    np.testing.assert_allclose(stats[L.STATE_KEY]["q50"], np.median(state, 0), rtol=1e-9)
    assert stats[L.STATE_KEY]["count"] == [n_frames]
    assert np.shape(stats[key]["mean"]) == (3, 1, 1) and 0 <= np.min(stats[key]["min"]) <= np.max(stats[key]["max"]) <= 1


def test_feature_stats_closed_form():
    stats = feature_stats(np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]]))
    assert stats["mean"] == [2.0, 1.0] and stats["min"] == [0.0, 1.0] and stats["max"] == [4.0, 1.0]
    np.testing.assert_allclose(stats["std"], [np.sqrt(8 / 3), 0.0])
    np.testing.assert_allclose(stats["q01"], [0.04, 1.0])  # linear interpolation: 0.01 * (3 - 1) * 2
    assert stats["q50"] == [2.0, 1.0] and stats["count"] == [3]


def test_round_trip_keeps_state_actions_prompts_and_frames(exported, tmp_path):
    assert main(["import", "--lerobot", str(exported / "lerobot"), "--out", str(tmp_path / "back")]) == 0
    original, back = _all_episodes(exported / "ds"), _all_episodes(tmp_path / "back")
    assert sorted(back) == sorted(original) == ["ep0", "ep1"]
    for name, episode in original.items():
        again = back[name]
        np.testing.assert_array_equal(again.state, episode.state)
        np.testing.assert_array_equal(again.action, episode.action)
        np.testing.assert_array_equal(again.keypoints, episode.keypoints)
        np.testing.assert_array_equal(again.keypoints_visible, episode.keypoints_visible)
        assert (again.prompt, again.task, again.collaborator, again.target_cube) == (
            episode.prompt, episode.task, episode.collaborator, episode.target_cube)
        np.testing.assert_allclose(again.timestamps, np.arange(len(episode)) / 10, atol=1e-6)
        for camera in CAMERAS:
            assert len(again.images[camera]) == len(episode)
            for a, b in zip(again.images[camera], episode.images[camera]):
                error = np.abs(decode_jpeg(a).astype(int) - decode_jpeg(b))
                # H.264 at crf 18 in yuv420p, then JPEG at quality 95: a few grey levels, each frame its own
                assert error.mean() < 3 and error.max() < 40
    assert read_trajectory(tmp_path / "back" / "trajectories" / "ep0.h5").hz == 10.0


def _write_other_lab(root, files=(((0, 12), (1, 9)), ((2, 7),)), fps=15):
    """A LeRobot folder as another lab's recorder writes it: state [x, y, z, qx, qy, qz, qw, gripper,
    16 joints], one AV1 camera, one task per episode; `files` lists the (episode, length) pairs of
    each data file and video file (episodes 0 and 1 share the first, episode 2 has the second).
    Frame k of the whole dataset is grey 8 k."""
    n = sum(length for episodes in files for _, length in episodes)
    rng = np.random.default_rng(0)
    quat_wxyz = rng.normal(size=(n, 4))
    quat_wxyz /= np.linalg.norm(quat_wxyz, axis=1, keepdims=True)
    state = np.concatenate([rng.normal(size=(n, 3)), quat_wxyz[:, [1, 2, 3, 0]], rng.normal(size=(n, 17))], 1)
    action = state.copy()
    action[:, [0, 1, 2, *range(7, 24)]] += 0.01  # the command leads the state; the quaternion stays unit
    key = "observation.images.cam_high"
    features = {"observation.state": {"dtype": "float32", "shape": [24], "names": None},
                "action": {"dtype": "float32", "shape": [24], "names": None},
                key: {"dtype": "video", "shape": [32, 32, 3], "names": ["height", "width", "channels"]}}
    (root / "meta").mkdir(parents=True)
    (root / L.INFO_PATH).write_text(json.dumps({"codebase_version": "v3.0", "fps": fps, "features": features,
                                                "data_path": L.DATA_PATH, "video_path": L.VIDEO_PATH}))
    L.write_tasks(root, ["fold the towel", "open the drawer", "wipe the table"])
    vector = lambda v: pa.FixedSizeListArray.from_arrays(pa.array(v.astype(np.float32).reshape(-1)), 24)
    rows, k = [], 0
    for file, episodes in enumerate(files):
        first, time = k, 0
        for e, length in episodes:
            rows.append({"episode_index": e, "length": length, f"videos/{key}/chunk_index": 0,
                         f"videos/{key}/file_index": file, f"videos/{key}/from_timestamp": time / fps,
                         f"videos/{key}/to_timestamp": (time + length) / fps})
            time += length
        k += time
        frame_index = np.concatenate([np.arange(length) for _, length in episodes])
        episode_index = np.concatenate([np.full(length, e) for e, length in episodes])
        data = root / L.DATA_PATH.format(chunk_index=0, file_index=file)
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"observation.state": vector(state[first:k]), "action": vector(action[first:k]),
                                 "timestamp": pa.array(frame_index / fps, pa.float32()), "frame_index": frame_index,
                                 "episode_index": episode_index, "index": np.arange(first, k),
                                 "task_index": episode_index}), data)
        video = root / L.VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=file)
        video.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(video), "w") as container:  # LeRobot's default codec
            stream = container.add_stream("libsvtav1", rate=fps)
            stream.width, stream.height, stream.pix_fmt = 32, 32, "yuv420p"
            for pts, grey in enumerate(range(first, k)):
                frame = av.VideoFrame.from_ndarray(np.full((32, 32, 3), 8 * grey, np.uint8), format="rgb24")
                frame.pts = pts
                container.mux(stream.encode(frame))
            container.mux(stream.encode())
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    mapping = {"state": {"column": "observation.state", "pos": [0, 1, 2], "quat": [6, 3, 4, 5],
                         "joints": list(range(8, 24))},
               "action": {"column": "action", "pos": [0, 1, 2], "quat": [6, 3, 4, 5], "joints": list(range(8, 24))},
               "cameras": {"front": key}, "prompt": "task"}
    return state, action, mapping


def test_import_of_another_labs_av1_dataset_through_a_mapping(tmp_path):
    state, action, mapping = _write_other_lab(tmp_path / "other")
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    assert main(["import", "--lerobot", str(tmp_path / "other"), "--out", str(tmp_path / "ds"),
                 "--map", str(tmp_path / "map.json"), "--val-fraction", "0.5"]) == 0
    episodes = _all_episodes(tmp_path / "ds")
    assert sorted(episodes) == ["episode_000000", "episode_000001", "episode_000002"]
    raw = lambda v: np.concatenate([v[:, :3], v[:, [6, 3, 4, 5]], v[:, 8:]], 1).astype(np.float32)
    for name, prompt, rows in (("episode_000000", "fold the towel", slice(0, 12)),
                               ("episode_000001", "open the drawer", slice(12, 21)),
                               ("episode_000002", "wipe the table", slice(21, 28))):
        episode = episodes[name]
        np.testing.assert_array_equal(episode.state, raw(state[rows]))
        np.testing.assert_array_equal(episode.action, raw(action[rows]))
        assert (episode.prompt, episode.task, episode.collaborator, episode.target_cube) == (prompt, "lerobot", "unknown", -1)
        assert not episode.keypoints_visible.any() and list(episode.images) == ["front"]
        # episode 1 starts at frame 12 of the first file, episode 2 at frame 0 of the second
        greys = [decode_jpeg(j).mean() for j in episode.images["front"]]
        np.testing.assert_allclose(greys, 8 * np.arange(rows.start, rows.stop), atol=3)


def test_bad_input_is_one_line_naming_file_and_field(exported, tmp_path, capsys):
    _, _, mapping = _write_other_lab(tmp_path / "other")
    cases = [
        ({**mapping, "cameras": {"front": "observation.images.nope"}}, "field 'cameras.front': got 'observation.images.nope'"),
        ({**mapping, "state": {**mapping["state"], "pos": [0, 1, 99]}}, r"field 'state.pos': got \[0, 1, 99\]; expected a list of 3 indices"),
        ({**mapping, "cameras": {"left_eye": "observation.images.cam_high"}}, "field 'cameras'"),
        ({**mapping, "state": {**mapping["state"], "quat": [3, 4, 5, 7]}}, "field 'state.quat': norm"),
    ]
    for bad, message in cases:
        (tmp_path / "map.json").write_text(json.dumps(bad))
        assert main(["import", "--lerobot", str(tmp_path / "other"), "--out", str(tmp_path / "ds"),
                     "--map", str(tmp_path / "map.json")]) == 1
        err = capsys.readouterr().err
        errors = [line for line in err.splitlines() if line.startswith("error: ")]  # the rest is progress bars
        assert len(errors) == 1 and "Traceback" not in err and not (tmp_path / "ds").exists()
        assert str(tmp_path) in errors[0] and re.search(message, errors[0]), err
    # the default mapping (export's layout) does not fit another lab's 24-D state
    assert main(["import", "--lerobot", str(tmp_path / "other"), "--out", str(tmp_path / "ds")]) == 1
    assert "the default mapping (no --map given): field 'cameras'" in capsys.readouterr().err
    info = json.loads((tmp_path / "other" / L.INFO_PATH).read_text())
    (tmp_path / "other" / L.INFO_PATH).write_text(json.dumps(info | {"codebase_version": "v2.1"}))
    assert main(["import", "--lerobot", str(tmp_path / "other"), "--out", str(tmp_path / "ds")]) == 1
    assert "info.json: field 'codebase_version': got 'v2.1'; expected 'v3.x'" in capsys.readouterr().err
    # nothing already there is touched
    before = sorted(p.relative_to(exported) for p in (exported / "lerobot").rglob("*"))
    assert main(["export", "--dataset", str(exported / "ds"), "--out", str(exported / "lerobot")]) == 1
    assert "field '--out': already exists" in capsys.readouterr().err
    assert sorted(p.relative_to(exported) for p in (exported / "lerobot").rglob("*")) == before
