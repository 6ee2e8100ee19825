"""Raw recordings: one HDF5 file per trajectory, every stream at its own rate (docs/DATA.md).

A rig or the simulator appends samples through `Recorder`; `read_recording` validates a file
against the schema and returns its streams. The layout is described field by field in
docs/DATA.md; the constants below are that description in code.

Why the file is opened in SWMR mode (single writer, multiple readers): HDF5 then orders its
metadata writes so that a file whose writer crashed is readable up to the last `flush`, which is
the crash behaviour the schema promises. SWMR forbids creating datasets after it is switched on,
so every stream is created, empty, when the recorder opens. Variable-length data is not SWMR-safe
either, so JPEG frames of a camera are appended to one growing byte pool (`jpeg`) with the end
offset of every frame in `jpeg_end`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import cv2
import h5py
import numpy as np

from vla_jax.rig import CAMERAS, NUM_HAND_JOINTS, NUM_KEYPOINTS

SCHEMA_VERSION = 1
JPEG_QUALITY = 95


class RecordingError(ValueError):
    """A recording that does not follow the schema; the message names the file and the field."""

    def __init__(self, path, field: str, problem: str):
        self.path, self.field = str(path), field
        super().__init__(f"{path}: field '{field}': {problem}")


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera, OpenCV convention (x right, y down, z forward), pixels at the recorded size.

    `world_from_camera` is the static 4x4 pose of a fixed camera; None for a moving (hand) camera,
    whose pose is then given with every frame.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_from_camera: np.ndarray | None = None

    @property
    def intrinsics(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True)
class RecordingMeta:
    task: str
    prompt: str
    target_cube: int
    collaborator: str
    cameras: tuple[CameraSpec, ...]
    extra: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class CameraStream:
    """Frames of one camera: timestamps [F], JPEG byte pool with end offsets, poses [F, 4, 4]."""

    spec: CameraSpec
    timestamps: np.ndarray
    jpeg: np.ndarray
    jpeg_end: np.ndarray
    world_from_camera: np.ndarray  # [F, 4, 4]; the static pose repeated for a fixed camera

    def encoded(self, i: int) -> bytes:
        start = 0 if i == 0 else int(self.jpeg_end[i - 1])
        return self.jpeg[start : int(self.jpeg_end[i])].tobytes()

    def decode(self, i: int) -> np.ndarray:
        return decode_jpeg(self.encoded(i))


@dataclasses.dataclass(frozen=True)
class Recording:
    path: Path
    meta: RecordingMeta
    complete: bool
    cameras: dict[str, CameraStream]
    state_t: np.ndarray  # [S]
    state: np.ndarray  # [S, 23] pos, quat (w, x, y, z), hand joints
    action_t: np.ndarray  # [A]
    action: np.ndarray  # [A, 23]
    keypoints_t: np.ndarray  # [P]; empty where the collaborator's hand is not known
    keypoints: np.ndarray  # [P, 21, 3] world frame, metres


def encode_jpeg(image_rgb: np.ndarray) -> bytes:
    """RGB uint8 [H, W, 3] -> JPEG bytes (OpenCV writes BGR, hence the swap)."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image_rgb[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("cv2.imencode failed on an image of shape %s" % (image_rgb.shape,))
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> RGB uint8 [H, W, 3]."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("not a decodable JPEG image (%d bytes)" % len(data))
    return image[..., ::-1]


def _grow(dataset: h5py.Dataset, rows: np.ndarray) -> None:
    n = dataset.shape[0]
    dataset.resize(n + len(rows), axis=0)
    dataset[n:] = rows


class Recorder:
    """Streams samples into one HDF5 file; use as a context manager.

    Samples are buffered and appended every `flush_every_s` seconds (wall clock) and on exit.
    Leaving the `with` block normally marks the file complete; an exception leaves it incomplete.
    Images are RGB uint8 [H, W, 3] at the camera's declared size.
    """

    def __init__(self, path, meta: RecordingMeta, flush_every_s: float = 1.0):
        self.path, self.meta, self.flush_every_s = Path(path), meta, flush_every_s
        self._specs = {c.name: c for c in meta.cameras}
        unknown = set(self._specs) - set(CAMERAS)
        if unknown:
            raise ValueError(f"{path}: unknown camera names {sorted(unknown)}; expected {CAMERAS}")
        if len(self._specs) != len(meta.cameras):
            raise ValueError(f"{path}: camera names repeat in RecordingMeta.cameras; expected each once")
        if meta.target_cube not in (-1, 0, 1):
            raise ValueError(f"{path}: target_cube {meta.target_cube}; expected 0 (red), 1 (blue) or -1 (unknown)")
        self._file: h5py.File | None = None
        self._buffers: dict[str, list] = {}
        self._last_flush = 0.0

    def __enter__(self) -> "Recorder":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = h5py.File(self.path, "w", libver="latest")
        m = self.meta
        f.attrs.update(schema_version=SCHEMA_VERSION, task=m.task, prompt=m.prompt,
                       target_cube=int(m.target_cube), collaborator=m.collaborator,
                       extra_json=json.dumps(m.extra), complete=False, created_unix=time.time())

        def stream(group, name, shape, dtype, chunk=256):
            return group.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape),
                                        chunks=(chunk, *shape), dtype=dtype)

        self._datasets = {}
        for spec in m.cameras:
            g = f.create_group(f"cameras/{spec.name}")
            g.attrs.update(width=spec.width, height=spec.height, fx=spec.fx, fy=spec.fy,
                           cx=spec.cx, cy=spec.cy)
            self._datasets[f"{spec.name}/timestamps"] = stream(g, "timestamps", (), np.float64)
            self._datasets[f"{spec.name}/jpeg"] = stream(g, "jpeg", (), np.uint8, chunk=1 << 16)
            self._datasets[f"{spec.name}/jpeg_end"] = stream(g, "jpeg_end", (), np.int64)
            if spec.world_from_camera is None:
                self._datasets[f"{spec.name}/world_from_camera"] = stream(g, "world_from_camera", (4, 4), np.float64)
            else:
                g.attrs["world_from_camera"] = np.asarray(spec.world_from_camera, np.float64)
        for group, fields in (("state", {"timestamps": (), "ee_pos": (3,), "ee_quat": (4,),
                                         "hand_joints": (NUM_HAND_JOINTS,)}),
                              ("action", {"timestamps": (), "action": (23,)}),
                              ("hand_keypoints", {"timestamps": (), "keypoints": (NUM_KEYPOINTS, 3)})):
            g = f.create_group(group)
            for name, shape in fields.items():
                self._datasets[f"{group}/{name}"] = stream(g, name, shape, np.float64)
        f.swmr_mode = True
        self._file = f
        self._buffers = {k: [] for k in self._datasets}
        self._pool_size = {spec.name: 0 for spec in m.cameras}
        self._last_flush = time.monotonic()
        return self

    def _require_open(self) -> None:
        if self._file is None:
            raise RuntimeError(f"{self.path}: Recorder used outside its `with` block")

    def _append(self, key: str, value) -> None:
        self._buffers[key].append(value)
        if time.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    def add_frame(self, camera: str, t: float, image: np.ndarray, world_from_camera=None) -> None:
        self._require_open()
        spec = self._specs.get(camera)
        if spec is None:
            raise ValueError(f"{self.path}: camera '{camera}' not declared in RecordingMeta.cameras")
        if image.dtype != np.uint8 or image.shape != (spec.height, spec.width, 3):
            raise ValueError(f"{self.path}: camera '{camera}': expected uint8 image "
                             f"({spec.height}, {spec.width}, 3), got {image.dtype} {image.shape}")
        moving = spec.world_from_camera is None
        if moving != (world_from_camera is not None):
            raise ValueError(f"{self.path}: camera '{camera}': world_from_camera must be given per "
                             f"frame exactly for moving cameras (CameraSpec.world_from_camera=None)")
        data = np.frombuffer(encode_jpeg(image), np.uint8)
        self._pool_size[camera] += len(data)
        self._buffers[f"{camera}/jpeg"].append(data)
        self._buffers[f"{camera}/jpeg_end"].append(self._pool_size[camera])
        if moving:
            self._buffers[f"{camera}/world_from_camera"].append(np.asarray(world_from_camera, np.float64))
        self._append(f"{camera}/timestamps", float(t))

    def add_state(self, t: float, ee_pos, ee_quat, hand_joints) -> None:
        self._require_open()
        self._buffers["state/ee_pos"].append(np.asarray(ee_pos, np.float64).reshape(3))
        self._buffers["state/ee_quat"].append(np.asarray(ee_quat, np.float64).reshape(4))
        self._buffers["state/hand_joints"].append(np.asarray(hand_joints, np.float64).reshape(NUM_HAND_JOINTS))
        self._append("state/timestamps", float(t))

    def add_action(self, t: float, action) -> None:
        self._require_open()
        self._buffers["action/action"].append(np.asarray(action, np.float64).reshape(23))
        self._append("action/timestamps", float(t))

    def add_hand_keypoints(self, t: float, keypoints) -> None:
        self._require_open()
        self._buffers["hand_keypoints/keypoints"].append(
            np.asarray(keypoints, np.float64).reshape(NUM_KEYPOINTS, 3))
        self._append("hand_keypoints/timestamps", float(t))

    def flush(self) -> None:
        for key, rows in self._buffers.items():
            if rows:
                _grow(self._datasets[key], np.concatenate(rows) if key.endswith("/jpeg") else np.stack(rows))
                rows.clear()
        self._file.flush()
        self._last_flush = time.monotonic()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.flush()
        self._file.close()
        self._file = None
        if exc_type is None:
            # h5py cannot rewrite attributes in SWMR mode: the completion flag is set once that mode is closed.
            with h5py.File(self.path, "r+") as f:
                f.attrs["complete"] = True


def _read_attr(path, attrs, name, kind, field=None):
    """Attribute `name` as a `kind` (str, bool, int or float); `field` names it in errors."""
    field = field or name
    if name not in attrs:
        raise RecordingError(path, field, f"missing file attribute (expected {kind.__name__})")
    value = attrs[name]
    if kind is str:
        if isinstance(value, bytes):
            value = value.decode(errors="replace")
        if not isinstance(value, str):
            raise RecordingError(path, field, f"expected a string, got {type(value).__name__}")
        return value
    # A number (or bool) stored as a scalar of a numeric HDF5 type; a string such as 'one' or
    # 'wide', an array or a complex value is a schema error, not something to coerce.
    array = np.asarray(value)
    if array.shape != () or array.dtype.kind not in "biuf":
        raise RecordingError(path, field, f"expected a scalar of type {kind.__name__}, got {_describe(value)}")
    if kind is bool:
        return bool(array)
    if kind is int and not (array.dtype.kind in "biu" or float(array).is_integer()):
        raise RecordingError(path, field, f"expected an int, got {array.item()!r}")
    return kind(array)


def _describe(value) -> str:
    """A short description of a wrongly typed value (its repr cut, as a file may hold anything)."""
    text = repr(value.decode(errors="replace") if isinstance(value, bytes) else value)
    return f"{type(value).__name__} {text[:40]}{'...' if len(text) > 40 else ''}"


def _read_stream(path, f, group: str, fields: dict, complete: bool) -> dict[str, np.ndarray]:
    """Read `group/field` datasets with the given trailing shapes, equal lengths, finite values.

    An incomplete file may have been cut between the fields' appends, so its fields are trimmed
    to their common length; in a complete file a length mismatch is an error.
    """
    if group not in f:
        raise RecordingError(path, group, f"missing stream (expected fields {sorted(fields)})")
    out = {}
    for name, shape in fields.items():
        key = f"{group}/{name}"
        if key not in f:
            raise RecordingError(path, key, f"missing dataset (expected shape [n, {', '.join(map(str, shape))}])")
        if not isinstance(f[key], h5py.Dataset) or f[key].dtype.kind not in "iuf":
            # strings, complex numbers or compound records cannot be a pose, a joint or a time
            got = "a group" if not isinstance(f[key], h5py.Dataset) else f"dtype {f[key].dtype}"
            raise RecordingError(path, key, f"expected real numbers (float or int), got {got}")
        try:
            data = f[key][()]
        except OSError as e:  # a chunk cut off by truncation
            raise RecordingError(path, key, f"unreadable data (truncated or corrupt file?): {e}") from e
        if data.shape[1:] != tuple(shape):
            raise RecordingError(path, key, f"expected shape [n{''.join(', %d' % s for s in shape)}], got {list(data.shape)}")
        out[name] = data
    lengths = {name: len(v) for name, v in out.items()}
    n = min(lengths.values())
    if len(set(lengths.values())) > 1:
        if complete:
            raise RecordingError(path, group, f"fields have different lengths {lengths}; expected equal")
        out = {name: v[:n] for name, v in out.items()}
    for name, v in out.items():
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            bad = int(np.argmax(~np.isfinite(v.reshape(len(v), -1)).all(axis=1)))
            raise RecordingError(path, f"{group}/{name}", f"non-finite value (NaN or inf) at sample {bad}; expected finite numbers")
    return out


def _check_timestamps(path, field: str, t: np.ndarray, min_samples: int) -> None:
    if len(t) < min_samples:
        raise RecordingError(path, field, f"{len(t)} samples; expected at least {min_samples}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        kind = "duplicate" if steps[i] == 0 else "non-monotonic"
        raise RecordingError(path, field, f"{kind} timestamps at samples {i}, {i + 1} "
                                          f"({t[i]!r}, {t[i + 1]!r}); expected strictly increasing seconds")


def _check_quaternions(path, field: str, q: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(norms - 1.0) > 1e-2):
        i = int(np.argmax(np.abs(norms - 1.0) > 1e-2))
        raise RecordingError(path, field, f"quaternion {i} has norm {norms[i]:.4f}; expected unit (w, x, y, z)")
    return q / norms[..., None]


def _read_camera(path, f, name: str, complete: bool) -> CameraStream:
    group = f"cameras/{name}"
    g = f[group]
    intr = {}
    for key in ("width", "height", "fx", "fy", "cx", "cy"):
        if key not in g.attrs:
            raise RecordingError(path, f"{group}@{key}", "missing camera attribute (expected a positive number)")
        intr[key] = _read_attr(path, g.attrs, key, int if key in ("width", "height") else float, f"{group}@{key}")
        if key in ("width", "height", "fx", "fy") and not intr[key] > 0:
            raise RecordingError(path, f"{group}@{key}", f"got {intr[key]}; expected a positive number")
        if not np.isfinite(intr[key]):
            raise RecordingError(path, f"{group}@{key}", f"got {intr[key]}; expected a finite number")
    static = "world_from_camera" in g.attrs
    fields = {"timestamps": (), "jpeg_end": ()} | ({} if static else {"world_from_camera": (4, 4)})
    s = _read_stream(path, f, group, fields, complete)
    if "jpeg" not in g or not isinstance(g["jpeg"], h5py.Dataset) or g["jpeg"].dtype != np.uint8 or g["jpeg"].ndim != 1:
        raise RecordingError(path, f"{group}/jpeg", "missing or not a 1-D uint8 dataset (expected the JPEG byte pool)")
    jpeg = g["jpeg"][()]
    n = len(s["timestamps"])
    if not complete:  # frames whose bytes did not reach the file before the crash are dropped
        n = int(np.searchsorted(s["jpeg_end"], len(jpeg), side="right"))
        s = {k: v[:n] for k, v in s.items()}
    if n and (np.any(np.diff(s["jpeg_end"]) <= 0) or s["jpeg_end"][-1] > len(jpeg)):
        raise RecordingError(path, f"{group}/jpeg_end", f"expected increasing end offsets within the {len(jpeg)}-byte pool")
    _check_timestamps(path, f"{group}/timestamps", s["timestamps"], 1)
    if static:
        pose = np.asarray(g.attrs["world_from_camera"])
        if pose.shape != (4, 4) or pose.dtype.kind not in "iuf" or not np.all(np.isfinite(pose)):
            raise RecordingError(path, f"{group}@world_from_camera",
                                 f"expected a finite real 4x4 matrix, got {pose.dtype} of shape {pose.shape}")
        pose = pose.astype(np.float64)
        poses = np.broadcast_to(pose, (n, 4, 4))
    else:
        poses = s["world_from_camera"]
    spec = CameraSpec(name=name, width=intr["width"], height=intr["height"],
                      fx=intr["fx"], fy=intr["fy"], cx=intr["cx"], cy=intr["cy"],
                      world_from_camera=poses[0] if static else None)
    return CameraStream(spec, s["timestamps"], jpeg, s["jpeg_end"], poses)


def _open_for_reading(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as e:
        # A crashed SWMR writer leaves the file flagged "open for write"; a SWMR reader may still
        # open it and sees everything up to the last flush.
        if "already open for write" not in str(e):
            raise
        return h5py.File(path, "r", libver="latest", swmr=True)


def read_recording(path) -> Recording:
    """Open and validate one raw recording; every problem raises `RecordingError`."""
    path = Path(path)
    try:
        f = _open_for_reading(path)
    except OSError as e:
        raise RecordingError(path, "<file>", f"not a readable HDF5 file (truncated or corrupt?): {e}") from e
    with f:
        version = _read_attr(path, f.attrs, "schema_version", int)
        if version != SCHEMA_VERSION:
            raise RecordingError(path, "schema_version", f"unknown schema version {version}; this reader knows {SCHEMA_VERSION}")
        complete = _read_attr(path, f.attrs, "complete", bool)
        target = _read_attr(path, f.attrs, "target_cube", int)
        if target not in (-1, 0, 1):
            raise RecordingError(path, "target_cube", f"got {target}; expected 0 (red), 1 (blue) or -1 (unknown)")
        try:
            extra = json.loads(_read_attr(path, f.attrs, "extra_json", str)) if "extra_json" in f.attrs else {}
        except json.JSONDecodeError as e:
            raise RecordingError(path, "extra_json", f"not valid JSON ({e}); expected a JSON object") from e
        if "cameras" not in f or not len(f["cameras"]):
            raise RecordingError(path, "cameras", f"missing stream (expected one group per camera of {CAMERAS})")
        unknown = sorted(set(f["cameras"]) - set(CAMERAS))
        if unknown:
            raise RecordingError(path, "cameras", f"unknown camera names {unknown}; expected names from {CAMERAS}")
        cameras = {name: _read_camera(path, f, name, complete) for name in CAMERAS if name in f["cameras"]}

        s = _read_stream(path, f, "state", {"timestamps": (), "ee_pos": (3,), "ee_quat": (4,),
                                            "hand_joints": (NUM_HAND_JOINTS,)}, complete)
        _check_timestamps(path, "state/timestamps", s["timestamps"], 2)
        quat = _check_quaternions(path, "state/ee_quat", s["ee_quat"])
        state = np.concatenate([s["ee_pos"], quat, s["hand_joints"]], axis=1)

        a = _read_stream(path, f, "action", {"timestamps": (), "action": (23,)}, complete)
        _check_timestamps(path, "action/timestamps", a["timestamps"], 2)
        action = a["action"].copy()
        action[:, 3:7] = _check_quaternions(path, "action/action[:, 3:7]", action[:, 3:7])

        if "hand_keypoints" in f:  # optional: only where the collaborator's hand is known
            k = _read_stream(path, f, "hand_keypoints", {"timestamps": (), "keypoints": (NUM_KEYPOINTS, 3)}, complete)
            if len(k["timestamps"]):
                _check_timestamps(path, "hand_keypoints/timestamps", k["timestamps"], 1)
        else:
            k = {"timestamps": np.zeros(0), "keypoints": np.zeros((0, NUM_KEYPOINTS, 3))}

        meta = RecordingMeta(task=_read_attr(path, f.attrs, "task", str),
                             prompt=_read_attr(path, f.attrs, "prompt", str), target_cube=target,
                             collaborator=_read_attr(path, f.attrs, "collaborator", str),
                             cameras=tuple(c.spec for c in cameras.values()), extra=extra)
    return Recording(path, meta, complete, cameras, s["timestamps"], state, a["timestamps"], action,
                     k["timestamps"], k["keypoints"])
