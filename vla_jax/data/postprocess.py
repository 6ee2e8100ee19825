"""Raw recordings -> post-processed trajectories on a fixed grid (paper: "Post-processing", 10 Hz).

    python -m vla_jax.data.postprocess --raw DIR [DIR ...] --out DIR [--hz 10] [--on-error fail|skip] [--replace]

Every stream is resampled onto the grid (vla_jax.data.sync), the prompt and the target cube are
copied from the recording, and the collaborator's hand keypoints are projected into every camera
(vla_jax.data.labels). Every frame kept is decoded once, so a bad JPEG is reported with its file
and frame. The output folder is written whole or not at all (vla_jax.data.staging): staged beside
--out and renamed into place at the end, so a failed or killed run leaves --out as it was. An
--out that holds anything is refused unless --replace is given; then the old folder (with any
tfds/ and stats.json built from it) is replaced only once the new one is complete.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vla_jax.data import sync
from vla_jax.data.labels import MediaPipeHandLabeller, hand_keypoints_2d
from vla_jax.data.recording import CameraStream, Recording, RecordingError, read_recording
from vla_jax.data.staging import exit_on_sigterm, staged
from vla_jax.data.trajectory import Trajectory, write_trajectory
from vla_jax.rig import CAMERAS, NUM_KEYPOINTS

RAW_SUFFIXES = (".h5", ".hdf5")


@dataclasses.dataclass(frozen=True)
class PostprocessConfig:
    hz: float = 10.0
    cameras: tuple[str, ...] = CAMERAS
    min_frames: int = 16  # the action chunk: shorter trajectories cannot give one full chunk
    keypoint_max_gap_s: float = 0.25  # a longer gap in the hand stream means "not tracked"
    allow_incomplete: bool = False
    hand_landmarker: str | None = None  # MediaPipe model for recordings without 3-D keypoints


def process_recording(rec: Recording, config: PostprocessConfig,
                      labeller: MediaPipeHandLabeller | None = None) -> Trajectory:
    """One validated recording -> one trajectory of T ticks; raises RecordingError on bad input."""
    if not rec.complete and not config.allow_incomplete:
        raise RecordingError(rec.path, "complete", "recording is marked incomplete (the recorder did "
                                                   "not finish); expected complete=True, or pass --allow-incomplete")
    for camera in config.cameras:
        if camera not in rec.cameras:
            raise RecordingError(rec.path, f"cameras/{camera}", f"missing stream; expected cameras {config.cameras}")
    cams = [rec.cameras[c] for c in config.cameras]
    ticks = sync.tick_grid([rec.state_t, rec.action_t] + [c.timestamps for c in cams], config.hz)
    if len(ticks) < config.min_frames:
        raise RecordingError(rec.path, "timestamps", f"the streams overlap for {len(ticks)} ticks at "
                                                     f"{config.hz:g} Hz; expected at least {config.min_frames} (one action chunk)")
    state = sync.interp_pose23(rec.state_t, rec.state, ticks)
    action = sync.interp_pose23(rec.action_t, rec.action, ticks)
    hand, hand_known = sync.interp_within(rec.keypoints_t, rec.keypoints, ticks, config.keypoint_max_gap_s)

    images, keypoints = {}, np.zeros((len(ticks), len(cams), NUM_KEYPOINTS, 2), np.float32)
    visible = np.zeros((len(ticks), len(cams)), bool)
    use_labeller = labeller is not None and len(rec.keypoints_t) == 0
    for n, cam in enumerate(cams):
        frame = sync.latest_at_or_before(cam.timestamps, ticks)
        decoded = {int(i): _decoded_frame(rec.path, cam, int(i)) for i in np.unique(frame)}
        images[cam.spec.name] = [cam.encoded(int(i)) for i in frame]
        for t, i in enumerate(frame):
            if use_labeller:
                keypoints[t, n], visible[t, n] = labeller(decoded[int(i)])
            else:
                # The pose of a moving camera is known at its frames; the frame shown at the tick.
                keypoints[t, n], visible[t, n] = hand_keypoints_2d(hand[t], bool(hand_known[t]),
                                                                   cam.world_from_camera[i], cam.spec)
    m = rec.meta
    return Trajectory(trajectory_id=rec.path.stem, task=m.task, prompt=m.prompt, target_cube=m.target_cube,
                      collaborator=m.collaborator, hz=config.hz, cameras=tuple(config.cameras),
                      timestamps=ticks, state=state.astype(np.float32), action=action.astype(np.float32),
                      images=images, keypoints=keypoints, keypoints_visible=visible,
                      source=rec.path.name, extra=m.extra)


def _decoded_frame(path: Path, cam: CameraStream, i: int) -> np.ndarray:
    """Frame i of a camera, decoded: every frame the dataset keeps is decoded once here, so a bad
    JPEG is reported with its file and frame now instead of at whatever training step draws it."""
    field = f"cameras/{cam.spec.name}/jpeg"
    try:
        image = cam.decode(i)
    except ValueError as e:
        raise RecordingError(path, field, f"frame {i}: {e}") from None
    if image.shape[:2] != (cam.spec.height, cam.spec.width):
        raise RecordingError(path, field, f"frame {i} is {image.shape[1]}x{image.shape[0]} pixels; expected the "
                                          f"declared {cam.spec.width}x{cam.spec.height}")
    return image


def list_raw_files(raw_dir: Path) -> list[Path]:
    if not raw_dir.is_dir():
        raise FileNotFoundError(f"{raw_dir}: field '--raw': not a folder; expected a folder of raw .h5 recordings")
    files = sorted(p for p in raw_dir.iterdir() if p.suffix in RAW_SUFFIXES and p.is_file())
    if not files:
        raise FileNotFoundError(f"{raw_dir}: field '--raw': empty input folder; expected raw "
                                f"recordings named *{' or *'.join(RAW_SUFFIXES)}")
    return files


def _as_recording_error(path: Path, error: Exception) -> RecordingError:
    """Any failure on one file as a RecordingError naming it: a file is free to hold anything, and
    under --on-error skip no single file may stop the run."""
    if isinstance(error, RecordingError):
        return error
    return RecordingError(path, "<file>", f"unreadable recording ({type(error).__name__}: {str(error)[:200]})")


def postprocess(raw_dirs, out_dir, config: PostprocessConfig = PostprocessConfig(),
                on_error: str = "fail", replace: bool = False) -> dict:
    """Process every recording in `raw_dirs` (one folder or several) into out_dir/trajectories;
    returns the run's report, also written to out_dir/report.json.

    on_error="fail" raises on the first bad file and leaves out_dir untouched; "skip" processes
    every good file and lists the skipped ones (file, field, error) in the report. An out_dir that
    holds anything raises FileExistsError unless `replace`.
    """
    if on_error not in ("fail", "skip"):
        raise ValueError(f"on_error: got {on_error!r}; expected 'fail' or 'skip'")
    raw_dirs = [Path(raw_dirs)] if isinstance(raw_dirs, (str, Path)) else [Path(r) for r in raw_dirs]
    out_dir = Path(out_dir)
    for raw in raw_dirs:
        if out_dir.absolute() in (raw.absolute(), *raw.absolute().parents):
            raise FileExistsError(f"{out_dir}: field '--out': holds the --raw folder {raw}; expected an output "
                                  f"folder outside the recordings")
    files = [path for raw in raw_dirs for path in list_raw_files(raw)]
    labeller = MediaPipeHandLabeller(config.hand_landmarker) if config.hand_landmarker else None
    report = {"raw": [str(r) for r in raw_dirs], "hz": config.hz, "cameras": list(config.cameras),
              "trajectories": [], "frames": 0, "skipped": []}
    with staged(out_dir, replace) as tmp:
        (tmp / "trajectories").mkdir()
        sources = {}
        for path in tqdm(files, desc="post-processing", unit="file"):
            try:
                trajectory = process_recording(read_recording(path), config, labeller)
                if trajectory.trajectory_id in sources:
                    raise RecordingError(path, "<file>", f"trajectory id '{trajectory.trajectory_id}' is taken by "
                                                         f"{sources[trajectory.trajectory_id]}; expected unique file names")
            except Exception as e:
                error = _as_recording_error(path, e)
                if on_error == "fail":
                    raise error from e
                report["skipped"].append({"file": str(path), "field": error.field, "error": str(error)})
                continue
            sources[trajectory.trajectory_id] = path
            write_trajectory(trajectory, tmp / "trajectories" / f"{trajectory.trajectory_id}.h5")
            report["trajectories"].append(trajectory.trajectory_id)
            report["frames"] += len(trajectory)
        (tmp / "report.json").write_text(json.dumps(report, indent=2))
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.data.postprocess", description=__doc__.split("\n")[0])
    parser.add_argument("--raw", required=True, type=Path, nargs="+", help="folder(s) of raw HDF5 recordings")
    parser.add_argument("--out", required=True, type=Path, help="output folder (trajectories/, report.json)")
    parser.add_argument("--hz", type=float, default=10.0)
    parser.add_argument("--on-error", choices=("fail", "skip"), default="fail")
    parser.add_argument("--replace", action="store_true",
                        help="replace an existing --out folder (only once the new one is complete)")
    parser.add_argument("--min-frames", type=int, default=PostprocessConfig.min_frames)
    parser.add_argument("--allow-incomplete", action="store_true", help="keep recordings whose writer crashed")
    parser.add_argument("--hand-landmarker", default=None,
                        help="MediaPipe hand_landmarker.task for recordings without 3-D hand keypoints")
    args = parser.parse_args(argv)
    config = PostprocessConfig(hz=args.hz, min_frames=args.min_frames, allow_incomplete=args.allow_incomplete,
                               hand_landmarker=args.hand_landmarker)
    try:
        report = postprocess(args.raw, args.out, config, args.on_error, args.replace)
    except (RecordingError, FileNotFoundError, FileExistsError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        print(f"nothing written to {args.out}", file=sys.stderr)
        return 1
    print(f"trajectories: {len(report['trajectories'])}, frames: {report['frames']}, "
          f"skipped: {len(report['skipped'])}")
    for s in report["skipped"]:
        print(f"  skipped {s['error']}")
    print(f"report: {args.out / 'report.json'}")
    return 0


if __name__ == "__main__":
    exit_on_sigterm()
    sys.exit(main())
