"""Raw recordings -> post-processed trajectories on a fixed grid (paper: "Post-processing", 10 Hz).

    python -m vla_jax.data.postprocess --raw DIR --out DIR [--hz 10] [--on-error fail|skip]

Every stream is resampled onto the grid (vla_jax.data.sync), the prompt and the target cube are
copied from the recording, and the collaborator's hand keypoints are projected into every camera
(vla_jax.data.labels). The run writes into a temporary folder beside --out and moves the result
in only at the end, so a failed run leaves --out as it was; files already in --out are kept,
except a trajectory of the same name, which a successful run replaces.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vla_jax.data import sync
from vla_jax.data.labels import MediaPipeHandLabeller, hand_keypoints_2d
from vla_jax.data.recording import CAMERA_NAMES, NUM_KEYPOINTS, Recording, RecordingError, read_recording
from vla_jax.data.trajectory import Trajectory, write_trajectory

RAW_SUFFIXES = (".h5", ".hdf5")


@dataclasses.dataclass(frozen=True)
class PostprocessConfig:
    hz: float = 10.0
    cameras: tuple[str, ...] = CAMERA_NAMES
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
        images[cam.spec.name] = [cam.encoded(int(i)) for i in frame]
        for t, i in enumerate(frame):
            if use_labeller:
                keypoints[t, n], visible[t, n] = labeller(cam.decode(int(i)))
            else:
                # The pose of a moving camera is known at its frames; the frame shown at the tick.
                keypoints[t, n], visible[t, n] = hand_keypoints_2d(hand[t], bool(hand_known[t]),
                                                                   cam.world_from_camera[i], cam.spec)
    m = rec.meta
    return Trajectory(trajectory_id=rec.path.stem, task=m.task, prompt=m.prompt, target_cube=m.target_cube,
                      collaborator=m.collaborator, hz=config.hz, cameras=tuple(config.cameras),
                      timestamps=ticks, state=state.astype(np.float32), action=action.astype(np.float32),
                      images=images, keypoints=keypoints, keypoints_visible=visible,
                      source=str(rec.path), extra=m.extra)


def list_raw_files(raw_dir: Path) -> list[Path]:
    if not raw_dir.is_dir():
        raise FileNotFoundError(f"{raw_dir}: field '--raw': not a folder; expected a folder of raw .h5 recordings")
    files = sorted(p for p in raw_dir.iterdir() if p.suffix in RAW_SUFFIXES and p.is_file())
    if not files:
        raise FileNotFoundError(f"{raw_dir}: field '--raw': empty input folder; expected raw "
                                f"recordings named *{' or *'.join(RAW_SUFFIXES)}")
    return files


def commit_output(tmp: Path, out: Path) -> None:
    """Move a finished run from `tmp` into `out` without removing anything else in `out`."""
    if not out.exists():
        os.replace(tmp, out)
        return
    for src in sorted(tmp.rglob("*")):
        if src.is_file():
            dst = out / src.relative_to(tmp)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
    shutil.rmtree(tmp)


def postprocess(raw_dir, out_dir, config: PostprocessConfig = PostprocessConfig(),
                on_error: str = "fail") -> dict:
    """Process every recording in raw_dir into out_dir/trajectories; returns the run's report.

    on_error="fail" raises on the first bad file and leaves out_dir untouched; "skip" processes
    every good file and lists the skipped ones (file, field, error) in out_dir/report.json.
    """
    if on_error not in ("fail", "skip"):
        raise ValueError(f"on_error: got {on_error!r}; expected 'fail' or 'skip'")
    raw_dir, out_dir = Path(raw_dir), Path(out_dir)
    files = list_raw_files(raw_dir)
    labeller = MediaPipeHandLabeller(config.hand_landmarker) if config.hand_landmarker else None
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp-"))
    tmp.chmod(0o755)  # mkdtemp's 0700 would become the output folder's mode
    report = {"raw": str(raw_dir), "hz": config.hz, "cameras": list(config.cameras),
              "trajectories": [], "frames": 0, "skipped": []}
    try:
        (tmp / "trajectories").mkdir()
        for path in tqdm(files, desc="post-processing", unit="file"):
            try:
                trajectory = process_recording(read_recording(path), config, labeller)
            except RecordingError as e:
                if on_error == "fail":
                    raise
                report["skipped"].append({"file": str(path), "field": e.field, "error": str(e)})
                continue
            write_trajectory(trajectory, tmp / "trajectories" / f"{trajectory.trajectory_id}.h5")
            report["trajectories"].append(trajectory.trajectory_id)
            report["frames"] += len(trajectory)
        (tmp / "report.json").write_text(json.dumps(report, indent=2))
        commit_output(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.data.postprocess", description=__doc__.split("\n")[0])
    parser.add_argument("--raw", required=True, type=Path, help="folder of raw HDF5 recordings")
    parser.add_argument("--out", required=True, type=Path, help="output folder (trajectories/, report.json)")
    parser.add_argument("--hz", type=float, default=10.0)
    parser.add_argument("--on-error", choices=("fail", "skip"), default="fail")
    parser.add_argument("--min-frames", type=int, default=PostprocessConfig.min_frames)
    parser.add_argument("--allow-incomplete", action="store_true", help="keep recordings whose writer crashed")
    parser.add_argument("--hand-landmarker", default=None,
                        help="MediaPipe hand_landmarker.task for recordings without 3-D hand keypoints")
    args = parser.parse_args(argv)
    config = PostprocessConfig(hz=args.hz, min_frames=args.min_frames, allow_incomplete=args.allow_incomplete,
                               hand_landmarker=args.hand_landmarker)
    try:
        report = postprocess(args.raw, args.out, config, args.on_error)
    except (RecordingError, FileNotFoundError, ImportError) as e:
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
    sys.exit(main())
