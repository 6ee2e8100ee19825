"""LeRobot's v3.0 dataset layout: paths, feature keys, and reading/writing its meta files.

From LeRobot's `datasets/utils.py` and `dataset_metadata.py` (codebase v3.0):

    meta/info.json                               codebase_version, fps, features, path templates, totals
    meta/stats.json                              {feature: {min, max, mean, std, count, q01, ...}}
    meta/tasks.parquet                           task (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet     one row per episode: length, tasks, data and video
                                                 file indices, from/to timestamps, stats/<feature>/<stat>
    data/chunk-000/file-000.parquet              one row per frame: vector features, timestamp,
                                                 frame_index, episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4          one stream per camera; the episodes one after another

An episode's frame at `timestamp` t is the video frame shown at `from_timestamp + t`.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from vla_jax.atomic import read_json
from vla_jax.rig import NUM_HAND_JOINTS, NUM_KEYPOINTS

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
DATA_PATH = DATA_DIR + "/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
# LeRobot's defaults: files per chunk folder, and the sizes at which its writer starts a new file
CHUNKS_SIZE, DATA_FILES_SIZE_MB, VIDEO_FILES_SIZE_MB = 1000, 100, 200

STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
KEYPOINTS_KEY = "observation.hand_keypoints"
KEYPOINTS_VISIBLE_KEY = "observation.hand_keypoints_visible"
TASK = "task"  # LeRobot's name for the language instruction of a frame (task_index -> tasks.parquet)
# Columns every LeRobot frame has (its DEFAULT_FEATURES), with their dtypes
INDEX_COLUMNS = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                 "task_index": "int64"}
# Prefix of the episode columns this project adds to meta/episodes (trajectory_id, task,
# collaborator, target_cube, split); LeRobot keeps columns it does not know
META_PREFIX = "vla_jax/"
# Names of the 23 raw state / action values: [pos(3), quat(4) (w, x, y, z), hand joints(16)]
RAW_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz", *(f"hand_joint_{j}" for j in range(NUM_HAND_JOINTS)))
ROBOT_TYPE = "franka_panda_16_joint_hand"


def check_new_folder(out_dir: Path) -> None:
    if out_dir.exists():
        raise FileExistsError(f"{out_dir}: field '--out': already exists; expected a new folder (nothing is overwritten)")


@contextlib.contextmanager
def staged_folder(out_dir: Path, action: str) -> Iterator[Path]:
    """A temporary folder beside `out_dir` (which must not exist) that becomes `out_dir` when the
    block ends normally and is removed if it fails, so a failed run leaves nothing behind."""
    check_new_folder(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.{action}-"))
    try:
        yield tmp
        tmp.chmod(0o755)
        os.replace(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def keypoint_names(cameras: tuple[str, ...]) -> list[str]:
    """Names of the flattened keypoints [N, 21, 2] -> N * 42 values, camera-major."""
    return [f"{camera}/{k}/{axis}" for camera in cameras for k in range(NUM_KEYPOINTS) for axis in "xy"]


def read_info(root: Path) -> dict:
    path = root / INFO_PATH
    info = read_json(path, "a LeRobot v3 dataset folder's info.json (meta/info.json beside data/ and videos/)")
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if not isinstance(version, str) or not version.startswith("v3."):
        raise ValueError(f"{path}: field 'codebase_version': got {version!r}; expected 'v3.x' (convert older "
                         f"datasets with LeRobot's convert_dataset_v21_to_v30 first)")
    for field, kind in (("fps", (int, float)), ("features", dict)):
        if not isinstance(info.get(field), kind):
            raise ValueError(f"{path}: field '{field}': got {info.get(field)!r}; expected a {kind}")
    return info


def read_parquet_folder(root: Path, folder: str, columns: list[str] | None = None) -> pa.Table:
    """The rows of every chunk-*/file-*.parquet under `folder`, in chunk and file order (the
    `columns` only, where given)."""
    paths = sorted((root / folder).glob("chunk-*/file-*.parquet"))
    if not paths:
        raise ValueError(f"{root / folder}: field '<files>': none; expected chunk-*/file-*.parquet files")
    tables = []
    for path in paths:
        try:
            names = pq.read_schema(path).names
            missing = [c for c in columns or () if c not in names]
            if missing:
                raise ValueError(f"{path}: field '{missing[0]}': missing; expected a column of that name "
                                 f"(the file has {names})")
            tables.append(pq.read_table(path, columns=columns))
        except pa.ArrowException as e:
            raise ValueError(f"{path}: field '<file>': not a readable parquet file ({e})") from None
    return pa.concat_tables(tables, promote_options="default")  # files may differ in optional columns


def read_tasks(root: Path) -> dict[int, str]:
    """task_index -> task string."""
    path = root / TASKS_PATH
    try:
        table = pq.read_table(path)
    except (FileNotFoundError, pa.ArrowException) as e:
        raise ValueError(f"{path}: field '<file>': unreadable ({e}); expected LeRobot's tasks.parquet") from None
    if "task" not in table.column_names or "task_index" not in table.column_names:
        raise ValueError(f"{path}: field 'task': got columns {table.column_names}; expected 'task' and 'task_index'")
    return dict(zip(table["task_index"].to_pylist(), table["task"].to_pylist()))


def write_tasks(root: Path, tasks: list[str]) -> None:
    """tasks.parquet as LeRobot writes it with pandas: the task strings are the frame's index.

    pandas is not a dependency here, so the pandas schema metadata that makes `pd.read_parquet`
    restore `task` as the index (LeRobot looks tasks up with `tasks.loc[task]`) is written directly.
    """
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    (root / TASKS_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), root / TASKS_PATH)
