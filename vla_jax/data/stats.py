"""Dataset statistics (`stats.json` beside every dataset; layout in docs/ARCHITECTURE.md).

Computed once when the dataset is built; training, evaluation and serving read them from here
and checkpoints carry a copy. Normalisers and the hand-joint PCA come from the **train** split
only (validation must not leak into the model's preprocessing); counts cover both splits.

"proprio_features" are the proprio encoding's standardisation (`vla_jax.actions.proprio`): the
per-feature mean and std of the train frames and of their within-episode increments.

The compact-action statistics pool every step of every action chunk, encoded relative to the
chunk's current state, because that is what the codec produces inside the train step
(`compact_actions(raw[t:t+K], state[t, None])`); chunk steps past an episode's end are left out.
"""

from __future__ import annotations

import collections
import json
import os
from pathlib import Path

import numpy as np

from vla_jax.atomic import read_json
from vla_jax.actions.codec import PCA, compact_actions, fit_pca
from vla_jax.actions.normalize import NormStats
from vla_jax.actions.proprio import fit_feature_stats

# 2: "proprio_features" added (the proprio history as standardised current frame + increments).
STATS_VERSION = 2
STATS_FILE = "stats.json"
REQUIRED_KEYS = ("version", "proprio", "proprio_features", "raw_action", "compact_action", "hand_pca", "counts", "split")


def chunk_pairs(action: np.ndarray, state: np.ndarray, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(raw action [M, 23], its chunk's current state [M, 23]) for every valid (t, k < chunk)."""
    t, k = np.meshgrid(np.arange(len(action)), np.arange(chunk), indexing="ij")
    valid = (t + k) < len(action)
    return action[(t + k)[valid]], state[t[valid]]


def compute_stats(trajectories: list, split: dict, chunk: int = 16) -> dict:
    """Statistics of trajectories (objects with trajectory_id, task, collaborator, state, action).

    `split` is {"seed", "val_fraction", "train": [ids], "val": [ids]}.
    """
    train_ids = set(split["train"])
    train = [t for t in trajectories if t.trajectory_id in train_ids]
    if not train:
        raise ValueError("compute_stats: the train split is empty; expected at least one trajectory")
    state = np.concatenate([t.state for t in train]).astype(np.float64)
    action = np.concatenate([t.action for t in train]).astype(np.float64)
    pca = fit_pca(action[:, 7:])  # all 16 components; a model keeps the leading k
    pairs = [chunk_pairs(t.action.astype(np.float64), t.state.astype(np.float64), chunk) for t in train]
    raw_chunk = np.concatenate([p[0] for p in pairs])
    ref_state = np.concatenate([p[1] for p in pairs])
    compact = np.asarray(compact_actions(raw_chunk, ref_state, pca))
    proprio = NormStats.compute(state)
    per_task = collections.Counter(t.task for t in trajectories)
    per_collaborator = collections.Counter(t.collaborator for t in trajectories)
    return {
        "version": STATS_VERSION,
        "proprio": proprio.to_json(),
        "proprio_features": fit_feature_stats([t.state for t in train], proprio.q01, proprio.q99),
        "raw_action": NormStats.compute(action).to_json(),
        "compact_action": NormStats.compute(compact).to_json(),
        "hand_pca": pca.to_json(),
        "counts": {
            "trajectories": len(trajectories),
            "frames": int(sum(len(t.state) for t in trajectories)),
            "per_task": dict(sorted(per_task.items())),
            "per_collaborator": dict(sorted(per_collaborator.items())),
            "per_split": {name: {"trajectories": len(ids), "frames": int(sum(len(t.state) for t in trajectories
                                                                             if t.trajectory_id in set(ids)))}
                          for name, ids in (("train", split["train"]), ("val", split["val"]))},
        },
        "split": split,
        "chunk": chunk,
    }


def write_stats(stats: dict, dataset_dir) -> Path:
    """Write stats.json atomically: a reader sees the old file or the new one, never a partial one."""
    path = Path(dataset_dir) / STATS_FILE
    tmp = path.with_name(f".{STATS_FILE}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(stats, indent=1))
    os.replace(tmp, path)
    return path


def stats_are_current(dataset_dir) -> bool:
    """Whether the dataset folder's stats.json was written by this code's statistics version."""
    try:
        return json.loads((Path(dataset_dir) / STATS_FILE).read_text()).get("version") == STATS_VERSION
    except (FileNotFoundError, json.JSONDecodeError, AttributeError):
        return False


def read_stats(path) -> dict:
    """stats.json (or a folder holding one), checked for version and keys."""
    path = Path(path)
    if path.is_dir():
        path = path / STATS_FILE
    stats = read_json(path, "the dataset statistics written by `python -m vla_jax.data.build`")
    if stats.get("version") != STATS_VERSION:
        raise ValueError(f"{path}: field 'version': got {stats.get('version')}; expected {STATS_VERSION} (statistics "
                         f"of older code: recompute them in place with `python -m vla_jax.data.build --processed "
                         f"DIR --out {path.parent} --refresh-stats`, DIR the folder holding trajectories/)")
    missing = [k for k in REQUIRED_KEYS if k not in stats]
    if missing:
        raise ValueError(f"{path}: fields {missing} missing; expected keys {list(REQUIRED_KEYS)}")
    return stats


def norm_stats(stats: dict, key: str) -> NormStats:
    """The normaliser for "proprio", "raw_action" or "compact_action"."""
    return NormStats.from_json(stats[key], source=f"stats.json['{key}']")


def hand_pca(stats: dict) -> PCA:
    return PCA.from_json(stats["hand_pca"], source="stats.json['hand_pca']")


def collaborators(stats: dict) -> list[str]:
    """The dataset's collaborator list; a batch's `collaborator` field indexes into it."""
    return sorted(stats["counts"]["per_collaborator"])
