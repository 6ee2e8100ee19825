"""Which LeRobot features are this project's state, action, cameras, prompt and hand labels.

A mapping is a JSON file (`--map`); indices select elements of a vector feature, the quaternion's
in (w, x, y, z) order (list them as [6, 3, 4, 5] for a dataset that stores x, y, z, w at 3..6):

    {"state":   {"column": "observation.state", "pos": [0, 1, 2], "quat": [3, 4, 5, 6],
                 "joints": [7, 8, ..., 22]},
     "action":  {"column": "action", "pos": [...], "quat": [...], "joints": [...]},
     "cameras": {"front": "observation.images.cam_high", "hand_left": "observation.images.wrist"},
     "prompt":  "task",
     "keypoints": "observation.hand_keypoints",                  optional, with keypoints_visible
     "keypoints_visible": "observation.hand_keypoints_visible"}

`prompt` is "task" (LeRobot's per-frame task string, through task_index and tasks.parquet) or a
string feature. Camera names are this project's (vla_jax.rig.CAMERAS), in the
order the trajectories' camera axis takes (the hand keypoints, camera-major, in the same order);
cameras must be video features. Without `--map`, `default_mapping` is the layout `export` writes.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from vla_jax.data.lerobot import layout as L
from vla_jax.rig import CAMERAS, JOINTS, NUM_KEYPOINTS, POSITION, QUATERNION, RAW_DIM

PARTS = {"pos": POSITION, "quat": QUATERNION, "joints": JOINTS}  # the parts of the raw layout (vla_jax.rig)
FIELDS = ("state", "action", "cameras", "prompt", "keypoints", "keypoints_visible")


@dataclasses.dataclass(frozen=True)
class VectorMap:
    column: str
    indices: tuple[int, ...]  # 23: pos, quat (w, x, y, z), joints

    def select(self, rows: np.ndarray) -> np.ndarray:
        """The feature's rows [F, D] -> raw vectors float32 [F, 23]."""
        return np.asarray(rows, np.float32)[:, list(self.indices)]


@dataclasses.dataclass(frozen=True)
class Mapping:
    state: VectorMap
    action: VectorMap
    cameras: tuple[tuple[str, str], ...]  # (our camera, LeRobot video key), in the mapping's order
    prompt: str  # L.TASK or a string feature
    keypoints: str | None = None  # float feature [N * 21 * 2], camera-major like L.keypoint_names
    keypoints_visible: str | None = None  # bool feature [N]

    def columns(self) -> list[str]:
        """The data columns an import reads."""
        names = [self.state.column, self.action.column, "timestamp", "frame_index", "episode_index"]
        names += ["task_index"] if self.prompt == L.TASK else [self.prompt]
        names += [c for c in (self.keypoints, self.keypoints_visible) if c]
        return list(dict.fromkeys(names))


def default_mapping(info: dict) -> dict:
    """The mapping of `export`'s layout, with the cameras and hand labels the dataset has."""
    vector = {name: list(range(RAW_DIM))[part] for name, part in PARTS.items()}
    features = info["features"]
    mapping = {"state": {"column": L.STATE_KEY, **vector}, "action": {"column": L.ACTION_KEY, **vector},
               "cameras": {key.removeprefix(L.IMAGE_PREFIX): key for key in features  # export's camera order
                           if key.removeprefix(L.IMAGE_PREFIX) in CAMERAS and key.startswith(L.IMAGE_PREFIX)},
               "prompt": L.TASK}
    if L.KEYPOINTS_KEY in features and L.KEYPOINTS_VISIBLE_KEY in features:
        mapping |= {"keypoints": L.KEYPOINTS_KEY, "keypoints_visible": L.KEYPOINTS_VISIBLE_KEY}
    return mapping


def read_mapping(path: Path | None, info: dict) -> Mapping:
    """The mapping in the JSON file `path` (default_mapping where None), checked against info.json."""
    if path is None:
        return parse_mapping(default_mapping(info), info, "the default mapping (no --map given)")
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: field '<file>': unreadable ({e}); expected a JSON mapping "
                         f"(vla_jax/data/lerobot/mapping.py shows the form)") from None
    return parse_mapping(raw, info, str(path))


def parse_mapping(raw, info: dict, where: str) -> Mapping:
    def fail(field: str, got, expected: str):
        raise ValueError(f"{where}: field '{field}': got {got!r}; expected {expected}")

    if not isinstance(raw, dict):
        fail("<mapping>", type(raw).__name__, "a JSON object with keys " + ", ".join(FIELDS))
    unknown = sorted(set(raw) - set(FIELDS))
    if unknown:
        fail(unknown[0], raw[unknown[0]], "one of the keys " + ", ".join(FIELDS))
    features = info["features"]

    def feature(field: str, key, dtypes: tuple[str, ...], shape_len: int | None = None) -> dict:
        if not isinstance(key, str) or key not in features:
            fail(field, key, f"a feature of the dataset's info.json ({', '.join(sorted(features))})")
        spec = features[key]
        if spec.get("dtype") not in dtypes or (shape_len is not None and len(spec.get("shape", ())) != shape_len):
            fail(field, f"{key}: {spec.get('dtype')} {spec.get('shape')}",
                 f"a {' or '.join(dtypes)} feature" + (f" of {shape_len} dimension(s)" if shape_len else ""))
        return spec

    def vector(field: str) -> VectorMap:
        part = raw.get(field)
        if not isinstance(part, dict) or set(part) != {"column", *PARTS}:
            fail(field, part, "an object with keys column, pos, quat, joints")
        size = feature(f"{field}.column", part["column"], ("float32", "float64"), 1)["shape"][0]
        indices = []
        for name, span in PARTS.items():
            count = len(range(RAW_DIM)[span])
            chosen = part[name]
            if (not isinstance(chosen, list) or len(chosen) != count
                    or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < size for i in chosen)):
                fail(f"{field}.{name}", chosen, f"a list of {count} indices into {part['column']} (0..{size - 1})")
            indices += chosen
        return VectorMap(part["column"], tuple(indices))

    cameras = raw.get("cameras")
    if not isinstance(cameras, dict) or not cameras or not set(cameras) <= set(CAMERAS):
        fail("cameras", cameras, f"an object from camera names ({', '.join(CAMERAS)}) to video features")
    for camera, key in cameras.items():
        feature(f"cameras.{camera}", key, ("video",))
    prompt = raw.get("prompt")
    if prompt != L.TASK:
        feature("prompt", prompt, ("string",))
    marks = (raw.get("keypoints"), raw.get("keypoints_visible"))
    if (marks[0] is None) != (marks[1] is None):
        fail("keypoints_visible" if marks[1] is None else "keypoints", None, "keypoints and keypoints_visible together")
    if marks[0] is not None:
        n = len(cameras)
        if feature("keypoints", marks[0], ("float32", "float64"), 1)["shape"][0] != n * NUM_KEYPOINTS * 2:
            fail("keypoints", features[marks[0]]["shape"], f"[{n * NUM_KEYPOINTS * 2}] (21 x 2 per mapped camera)")
        if feature("keypoints_visible", marks[1], ("bool",), 1)["shape"][0] != n:
            fail("keypoints_visible", features[marks[1]]["shape"], f"[{n}] (one per mapped camera)")
    return Mapping(vector("state"), vector("action"), tuple(cameras.items()), prompt, *marks)
