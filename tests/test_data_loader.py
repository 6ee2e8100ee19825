"""Dataset build, statistics and the loader, on a round trip from synthetic raw recordings.

recording -> postprocess -> TFDS dataset + stats.json -> loader batches, compared with the
post-processed trajectories they came from.
"""

import dataclasses
import importlib.util
import json
import shutil

import numpy as np
import pytest

from vla_jax.actions.proprio import IDENTITY_PROPRIO_NORM, PROPRIO_FEATURES, frame_features
from vla_jax.data import postprocess as pp
from vla_jax.data.build import build_dataset, main as build_main
from vla_jax.data.dataset import episode_rewards, read_episodes, split_trajectories, tfds_folder
from vla_jax.data.loader import Loader, LoaderConfig, LoaderState, chunk_indices, history_indices
from vla_jax.data.recording import decode_jpeg
from vla_jax.data.stats import read_stats, stats_are_current
from vla_jax.data.synthetic import write_synthetic_recording
from vla_jax.data.trajectory import read_trajectory
from vla_jax.data.transforms import DINO_NORMALIZE, IMAGENET_MEAN, IMAGENET_STD, SIGLIP_NORMALIZE, ResizeImage
from vla_jax.experiment.datasets import PROCESSED, build_name, dataset_name, ensure_dataset

SUCCESS_TIME_S = 0.55  # ep0 succeeds here: at 10 Hz from t = 0, tick 6 (0.6 s) is the first at or after it
SMALL = LoaderConfig(batch_size=4, image_size=16, workers=2, prefetch=2, max_prompt_len=32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    for i in range(4):
        write_synthetic_recording(root / "raw" / f"ep{i}.h5", seed=i, duration_s=1.8 + 0.2 * i, image_size=24,
                                  task=("pick", "pass")[i % 2], target_cube=(0, 1, -1, 0)[i], collaborator="AB"[i // 2],
                                  outcome={"success": True, "success_time": SUCCESS_TIME_S} if i == 0 else None)
    pp.postprocess(root / "raw", root / "ds")
    stats = build_dataset(root / "ds", val_fraction=0.25, seed=3)
    return root / "ds", stats


def test_stats_layout(dataset):
    path, stats = dataset
    on_disk = json.loads((path / "stats.json").read_text())
    assert on_disk == json.loads(json.dumps(stats))
    for key, dim in (("proprio", 23), ("raw_action", 23), ("compact_action", 22)):
        assert set(stats[key]) == {"mean", "std", "q01", "q99", "min", "max"}
        assert all(len(v) == dim for v in stats[key].values())
    pca = stats["hand_pca"]
    assert len(pca["mean"]) == 16 and np.shape(pca["components"]) == (16, 16)
    np.testing.assert_allclose(sum(pca["explained_variance_ratio"]), 1.0, atol=1e-5)
    counts = stats["counts"]
    assert counts["trajectories"] == 4 and counts["per_collaborator"] == {"A": 2, "B": 2}
    assert counts["per_task"] == {"pass": 2, "pick": 2}
    split = stats["split"]
    assert len(split["val"]) == 1 and sorted(split["train"] + split["val"]) == ["ep0", "ep1", "ep2", "ep3"]
    assert split["seed"] == 3 and split["val_fraction"] == 0.25
    # Normalisers come from the train split only: the proprio mean is the train frames' mean.
    train = [read_trajectory(path / "trajectories" / f"{i}.h5") for i in split["train"]]
    np.testing.assert_allclose(stats["proprio"]["mean"], np.concatenate([t.state for t in train]).mean(0), atol=1e-5)
    assert counts["frames"] == sum(len(read_trajectory(p)) for p in (path / "trajectories").glob("*.h5"))


def test_proprio_feature_stats_come_from_train_episodes(dataset):
    """Frame statistics over the train frames; increments only within an episode (a jump from one
    episode's end to the next one's start is not a motion)."""
    path, stats = dataset
    train = [read_trajectory(path / "trajectories" / f"{i}.h5") for i in stats["split"]["train"]]
    norm = dataclasses.replace(IDENTITY_PROPRIO_NORM, q01=tuple(stats["proprio"]["q01"]), q99=tuple(stats["proprio"]["q99"]))
    frames = [np.asarray(frame_features(t.state, norm), np.float64) for t in train]
    steps = np.concatenate([np.diff(f, axis=0) for f in frames])
    features = stats["proprio_features"]
    np.testing.assert_allclose(features["frame_mean"], np.concatenate(frames).mean(0), atol=1e-5)
    np.testing.assert_allclose(features["frame_std"], np.concatenate(frames).std(0) + 1e-3, atol=1e-5)
    np.testing.assert_allclose(features["step_mean"], steps.mean(0), atol=1e-6)
    np.testing.assert_allclose(features["step_std"], steps.std(0) + 1e-3, atol=1e-6)
    assert all(len(v) == PROPRIO_FEATURES for v in features.values())


def test_stale_stats_are_named_and_refreshed_in_place(dataset, tmp_path, capsys):
    """Statistics of older code: reading them names the fix; `--refresh-stats` rewrites stats.json
    with the same split (equal to a fresh build's) and leaves tfds/ alone; the experiment cache
    refreshes its own datasets."""
    path, stats = dataset
    copy = tmp_path / "ds"
    shutil.copytree(path, copy)
    old = {k: v for k, v in stats.items() if k != "proprio_features"} | {"version": 1}
    (copy / "stats.json").write_text(json.dumps(old))
    tfds_files = sorted(p.relative_to(copy) for p in (copy / "tfds").rglob("*"))
    with pytest.raises(ValueError, match="got 1; expected 2.*--refresh-stats"):
        read_stats(copy)
    assert not stats_are_current(copy)
    assert build_main(["--processed", str(copy), "--refresh-stats"]) == 0
    assert json.loads((copy / "stats.json").read_text()) == json.loads(json.dumps(stats))
    assert sorted(p.relative_to(copy) for p in (copy / "tfds").rglob("*")) == tfds_files
    assert stats_are_current(copy) and not list(copy.glob(".stats.json.tmp-*"))
    folder = tmp_path / "root" / dataset_name("pick", ("A",), 4, 0, 24)
    shutil.copytree(path, folder / PROCESSED)
    cached = folder / build_name(0.25, 16)
    shutil.copytree(path, cached, ignore=shutil.ignore_patterns("trajectories"))
    (cached / "stats.json").write_text(json.dumps(old))
    assert ensure_dataset(tmp_path / "root", "pick", ("A",), 4, 0, 0.25, 16, image_size=24) == cached
    assert json.loads((cached / "stats.json").read_text()) == json.loads(json.dumps(stats))
    (copy / "trajectories" / f"{stats['split']['val'][0]}.h5").unlink()
    assert build_main(["--processed", str(copy), "--refresh-stats"]) == 1
    assert "expected the trajectories this dataset was built from" in capsys.readouterr().err
    assert json.loads((copy / "stats.json").read_text()) == json.loads(json.dumps(stats))  # untouched


def test_split_is_deterministic_by_trajectory():
    ids = [f"t{i}" for i in range(20)]
    a = split_trajectories(ids, 0.2, seed=5)
    assert a == split_trajectories(list(reversed(ids)), 0.2, seed=5)
    assert len(a["val"]) == 4 and not set(a["val"]) & set(a["train"])
    assert a != split_trajectories(ids, 0.2, seed=6)


def test_build_refuses_to_overwrite(dataset, capsys):
    path, _ = dataset
    assert build_main(["--processed", str(path)]) == 1
    err = capsys.readouterr().err
    assert "already built there" in err and "--replace" in err


def test_episodes_read_back_without_tensorflow(dataset):
    import sys

    path, stats = dataset
    episodes = read_episodes(path, "train")
    assert "tensorflow" not in sys.modules
    assert [e.trajectory_id for e in episodes] == stats["split"]["train"]
    for ep in episodes:
        traj = read_trajectory(path / "trajectories" / f"{ep.trajectory_id}.h5")
        np.testing.assert_array_equal(ep.state, traj.state)
        np.testing.assert_array_equal(ep.action, traj.action)
        np.testing.assert_array_equal(ep.keypoints_visible, traj.keypoints_visible)
        assert ep.images["front"] == traj.images["front"] and ep.prompt == traj.prompt


def _rlds_records(path):
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(str(tfds_folder(path)))
    skip = {"steps": {"observation": {f"image_{c}": tfds.decode.SkipDecoding() for c in builder.info.metadata["cameras"]}}}
    for split in builder.info.splits:
        source = builder.as_data_source(split=split, decoders=skip)
        yield from (source[i] for i in range(len(source)))


def test_rlds_reward_discount_and_source(dataset):
    """reward 1 at the first tick at or after the recorded success (0 where none is recorded),
    discount 1 throughout, and the source is the recording's own file name."""
    path, _ = dataset
    records = {r["episode_metadata"]["trajectory_id"].decode(): r for r in _rlds_records(path)}
    assert sorted(records) == ["ep0", "ep1", "ep2", "ep3"]
    for name, record in records.items():
        steps = [record["steps"][t] for t in range(len(record["steps"]))]
        reward = np.array([s["reward"] for s in steps])
        expected = np.zeros(len(steps), np.float32)
        if name == "ep0":
            expected[6] = 1.0
        np.testing.assert_array_equal(reward, expected)
        np.testing.assert_array_equal([s["discount"] for s in steps], np.ones(len(steps), np.float32))
        assert [bool(s["is_last"]) for s in steps] == [False] * (len(steps) - 1) + [True]
        assert record["episode_metadata"]["source"].decode() == f"{name}.h5"


def test_episode_rewards_closed_form():
    ticks = np.arange(5) / 10.0
    np.testing.assert_array_equal(episode_rewards(ticks, {"success": True, "success_time": 0.2}), [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(episode_rewards(ticks, {"success": True, "success_time": 0.21}), [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(episode_rewards(ticks, {"success": True, "success_time": 9.0}), [0, 0, 0, 0, 1])
    for extra in ({}, {"success": False, "success_time": 0.2}, {"success": True}):  # no success recorded
        np.testing.assert_array_equal(episode_rewards(ticks, extra), np.zeros(5))


def test_tfrecord_build_reads_through_tf_data(dataset, tmp_path):
    pytest.importorskip("tensorflow", reason="TensorFlow is not installed: TFDS writes and reads tfrecord only with it")
    import tensorflow_datasets as tfds

    path, _ = dataset
    shutil.copytree(path / "trajectories", tmp_path / "ds" / "trajectories")
    assert build_main(["--processed", str(tmp_path / "ds"), "--file-format", "tfrecord"]) == 0
    builder = tfds.builder_from_directory(str(tfds_folder(tmp_path / "ds")))
    episodes = {}
    for split in builder.info.splits:
        for episode in builder.as_dataset(split=split).as_numpy_iterator():
            episodes[episode["episode_metadata"]["trajectory_id"].decode()] = episode
    for name, episode in episodes.items():
        traj = read_trajectory(path / "trajectories" / f"{name}.h5")
        np.testing.assert_array_equal(np.stack(list(episode["steps"]["action"])), traj.action)
    assert sorted(episodes) == ["ep0", "ep1", "ep2", "ep3"]


def test_tfrecord_without_tensorflow_is_a_clear_error(dataset, tmp_path, capsys):
    if importlib.util.find_spec("tensorflow") is not None:
        pytest.skip("TensorFlow is installed: the tfrecord build itself is tested")
    path, _ = dataset
    assert build_main(["--processed", str(path), "--out", str(tmp_path / "out"), "--file-format", "tfrecord"]) == 1
    assert "tfrecord needs TensorFlow" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_history_and_chunk_indices():
    np.testing.assert_array_equal(history_indices(0, 3), [0, 0, 0])
    np.testing.assert_array_equal(history_indices(1, 2), [0, 1])
    np.testing.assert_array_equal(history_indices(5, 3), [3, 4, 5])
    idx, mask = chunk_indices(8, 4, 10)
    np.testing.assert_array_equal(idx, [8, 9, 9, 9])
    np.testing.assert_array_equal(mask, [True, True, False, False])


def test_samples_at_episode_start_and_end(dataset):
    path, _ = dataset
    loader = Loader(path, SMALL)
    ep = loader.episodes[0]
    first = loader.sample(0, 0)
    np.testing.assert_array_equal(first["proprio"], np.stack([ep.state[0], ep.state[0]]))
    np.testing.assert_array_equal(first["state"], ep.state[0])
    np.testing.assert_array_equal(first["raw_actions"], ep.action[:16])
    assert first["action_mask"].all()
    t = len(ep) - 3
    last = loader.sample(0, t)
    np.testing.assert_array_equal(last["action_mask"], np.arange(16) < 3)
    np.testing.assert_array_equal(last["raw_actions"][:3], ep.action[t:])
    np.testing.assert_array_equal(last["raw_actions"][3:], np.repeat(ep.action[-1:], 13, axis=0))
    np.testing.assert_array_equal(last["proprio"], ep.state[t - 1 : t + 1])


def test_batch_contract_shapes_and_values(dataset):
    path, stats = dataset
    loader = Loader(path, SMALL)
    batch = next(iter(loader))
    b, n, r = 4, 4, 16
    expected = {"pixels_siglip": ((b, n, r, r, 3), np.float32), "pixels_dino": ((b, n, r, r, 3), np.float32),
                "tokens": ((b, 32), np.int32), "token_mask": ((b, 32), np.bool_), "proprio": ((b, 2, 23), np.float32),
                "state": ((b, 23), np.float32),
                "raw_actions": ((b, 16, 23), np.float32), "action_mask": ((b, 16), np.bool_),
                "keypoints": ((b, n, 21, 2), np.float32), "keypoints_visible": ((b, n), np.bool_),
                "target_cube": ((b,), np.int32), "collaborator": ((b,), np.int32)}
    assert {k: (v.shape, v.dtype) for k, v in batch.items()} == expected
    np.testing.assert_array_equal(batch["state"], batch["proprio"][:, -1])
    # Recompute the first sample's images and labels by hand from the stored trajectory.
    frame = loader._permutation(0)[0]
    e, t = loader._frame_episode[frame], loader._frame_step[frame]
    ep = loader.episodes[e]
    image = ResizeImage(16)(decode_jpeg(ep.images["top"][t])).astype(np.float32) / 255
    np.testing.assert_allclose(batch["pixels_siglip"][0, 3], (image - 0.5) / 0.5, atol=1e-5)
    np.testing.assert_allclose(batch["pixels_dino"][0, 3], (image - IMAGENET_MEAN) / IMAGENET_STD, atol=1e-5)
    assert batch["target_cube"][0] == ep.target_cube
    assert batch["collaborator"][0] == sorted(stats["counts"]["per_collaborator"]).index(ep.collaborator)
    text = bytes(int(i) - 3 for i in batch["tokens"][0][batch["token_mask"][0]][1:]).decode()
    assert text == ep.prompt and batch["tokens"][0][~batch["token_mask"][0]].sum() == 0


def test_camera_subset_selects_keypoint_columns(dataset):
    path, _ = dataset
    loader = Loader(path, LoaderConfig(batch_size=2, image_size=16, cameras=("top", "front")))
    s = loader.sample(1, 4)
    ep = loader.episodes[1]
    np.testing.assert_array_equal(s["keypoints"], ep.keypoints[4, [3, 2]])
    with pytest.raises(ValueError, match="cameras"):
        Loader(path, LoaderConfig(cameras=("front", "side")))


def take(loader, n):
    it = iter(loader)
    return [next(it) for _ in range(n)]


def test_deterministic_for_a_seed_and_independent_of_workers(dataset):
    path, _ = dataset
    a = take(Loader(path, SMALL), 3)
    b = take(Loader(path, LoaderConfig(**{**SMALL.__dict__, "workers": 1, "prefetch": 1})), 3)
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    c = take(Loader(path, LoaderConfig(**{**SMALL.__dict__, "seed": 1})), 1)[0]
    assert not np.array_equal(a[0]["raw_actions"], c["raw_actions"])


def test_epoch_covers_every_frame_once(dataset):
    path, _ = dataset
    loader = Loader(path, LoaderConfig(batch_size=1, image_size=8))
    order = loader._permutation(0)
    assert sorted(order) == list(range(loader.num_frames))
    assert not np.array_equal(order, loader._permutation(1))


def test_resume_continues_the_same_stream(dataset):
    path, _ = dataset
    loader = Loader(path, SMALL)
    steps = loader.steps_per_epoch + 2  # past an epoch boundary
    full = take(loader, steps + 2)
    first = Loader(path, SMALL)
    take(first, steps)
    saved = json.loads(json.dumps(first.state.to_dict()))
    assert saved == {"epoch": 1, "index": (steps * 4) % loader.num_frames, "seed": 0}
    resumed = Loader(path, SMALL)
    resumed.restore(LoaderState.from_dict(saved))
    for x, y in zip(full[steps:], take(resumed, 2)):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    with pytest.raises(ValueError, match="seed"):
        resumed.restore(LoaderState(0, 0, seed=99))




def test_normalisation_constants():
    pixels = np.array([[[0, 128, 255]]], np.uint8)
    np.testing.assert_allclose(SIGLIP_NORMALIZE(pixels), [[[-1.0, 128 / 255 * 2 - 1, 1.0]]], atol=1e-6)
    np.testing.assert_allclose(DINO_NORMALIZE(pixels)[0, 0],
                               (np.array([0, 128, 255]) / 255 - IMAGENET_MEAN) / IMAGENET_STD, atol=1e-6)


def test_resize_of_a_constant_image_is_constant():
    image = np.full((48, 32, 3), 77, np.uint8)
    assert (ResizeImage(16)(image) == 77).all() and ResizeImage(64)(image).shape == (64, 64, 3)


def test_chunk_pairs_closed_form():
    from vla_jax.data.stats import chunk_pairs

    action = np.arange(3)[:, None] * np.ones((1, 23))
    state = 10 + action
    raw, ref = chunk_pairs(action, state, chunk=2)
    # (t, k): (0, 0), (0, 1), (1, 0), (1, 1), (2, 0); (2, 1) is past the end
    np.testing.assert_array_equal(raw[:, 0], [0, 1, 1, 2, 2])
    np.testing.assert_array_equal(ref[:, 0], [10, 10, 11, 11, 12])


def test_stats_values_against_the_synthetic_motion(dataset):
    path, stats = dataset
    train = [read_trajectory(path / "trajectories" / f"{i}.h5") for i in stats["split"]["train"]]
    # The synthetic rotation turns about z at 0.3 rad/s and commands lead the state by 0.1 s, so the
    # compact rotation of chunk step k is (0, 0, 0.3 (0.1 k + 0.1)) exactly (slerp is exact here).
    expected_rz, expected_dx = [], []
    for traj in train:
        for t in range(len(traj)):
            for k in range(min(16, len(traj) - t)):
                expected_rz.append(0.3 * (0.1 * k + 0.1))
                expected_dx.append(traj.action[t + k, 0] - traj.state[t, 0])
    compact = stats["compact_action"]
    np.testing.assert_allclose(compact["mean"][5], np.mean(expected_rz), atol=1e-4)
    np.testing.assert_allclose(compact["max"][5], max(expected_rz), atol=1e-4)
    np.testing.assert_allclose(compact["mean"][3:5], [0, 0], atol=1e-5)
    np.testing.assert_allclose(compact["mean"][0], np.mean(expected_dx), atol=1e-5)
    # Joints 0.5 sin(t + j) span the two functions sin t, cos t: two components hold all variance.
    ratio = np.asarray(stats["hand_pca"]["explained_variance_ratio"])
    assert ratio[:2].sum() > 1 - 1e-5 and np.all(np.diff(ratio) <= 1e-7)


def test_serving_transform_reproduces_the_training_sample(dataset):
    path, _ = dataset
    loader = Loader(path, SMALL)
    ep, t = loader.episodes[2], 5
    s = loader.sample(2, t)
    images = [decode_jpeg(ep.images[c][t]) for c in SMALL.cameras]
    served = loader.transform.model_inputs([images], [ep.prompt], s["proprio"][None])
    for key in ("tokens", "token_mask", "proprio"):
        np.testing.assert_array_equal(served[key][0], s[key])
    np.testing.assert_array_equal(served["proprio"][0, -1], s["state"])
    # The served path normalises the same resized uint8 pixels on the device, per encoder.
    np.testing.assert_array_equal(SIGLIP_NORMALIZE(served["images"][0]), s["pixels_siglip"])
    np.testing.assert_array_equal(DINO_NORMALIZE(served["images"][0]), s["pixels_dino"])


def test_build_fails_cleanly_on_a_corrupt_trajectory(dataset, tmp_path, capsys):
    path, _ = dataset
    processed = tmp_path / "processed"
    (processed / "trajectories").mkdir(parents=True)
    (processed / "trajectories" / "ep0.h5").write_bytes((path / "trajectories" / "ep0.h5").read_bytes())
    (processed / "trajectories" / "bad.h5").write_bytes(b"garbage")
    assert build_main(["--processed", str(processed)]) == 1
    err = capsys.readouterr().err
    assert str(processed / "trajectories" / "bad.h5") in err and "<file>" in err
    assert sorted(p.name for p in processed.iterdir()) == ["trajectories"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["processed"]


def test_loader_config_rejects_bad_values():
    with pytest.raises(ValueError, match="chunk"):
        LoaderConfig(chunk=0)
    with pytest.raises(ValueError, match="split"):
        LoaderConfig(split="test")
    with pytest.raises(ValueError, match="LoaderConfig.prompt"):
        LoaderConfig(prompt="verbose")


def test_worded_prompts():
    from vla_jax.data.prompts import worded_prompt

    assert worded_prompt("tacit", "pick up the cube the person is pointing at", "pick", 1, "ep") == \
        "pick up the cube the person is pointing at"
    assert worded_prompt("explicit", "anything", "pick", 0, "ep") == "pick up the red cube"
    assert worded_prompt("explicit", "anything", "pass", 1, "ep") == "pass the blue cube to the person"
    with pytest.raises(ValueError, match="ep7: field 'target_cube': -1"):
        worded_prompt("explicit", "", "pick", -1, "ep7")
    with pytest.raises(ValueError, match="field 'task': 'stack'"):
        worded_prompt("explicit", "", "stack", 0, "ep7")


def test_explicit_prompts_name_each_episodes_cube(dataset):
    path, _ = dataset
    colours = {0: "red", 1: "blue"}
    for split in ("train", "val"):
        config = dataclasses.replace(SMALL, split=split, prompt="explicit")
        episodes = read_episodes(path, split)
        if any(e.target_cube < 0 for e in episodes):  # ep2's cube is unknown: no explicit wording
            with pytest.raises(ValueError, match=r"trajectory ep2: field 'target_cube': -1"):
                Loader(path, config)
            continue
        loader, tacit = Loader(path, config), Loader(path, dataclasses.replace(config, prompt="tacit"))
        for i, episode in enumerate(episodes):
            expected = {"pick": "pick up the {} cube", "pass": "pass the {} cube to the person"}[episode.task]
            tokens = loader.transform.prompt(expected.format(colours[episode.target_cube]))["tokens"]
            np.testing.assert_array_equal(loader.sample(i, 0)["tokens"], tokens)
            np.testing.assert_array_equal(tacit.sample(i, 0)["tokens"], tacit.transform.prompt(episode.prompt)["tokens"])
