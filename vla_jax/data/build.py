"""Post-processed trajectories -> TFDS dataset + stats.json, in one dataset folder.

    python -m vla_jax.data.build --processed DIR [--out DIR] [--val-fraction 0.1] [--seed 0] [--chunk 16] \
        [--file-format array_record|tfrecord] [--replace]
    python -m vla_jax.data.build --processed DIR [--out DIR] --refresh-stats

--processed is the --out folder of `vla_jax.data.postprocess` (it holds trajectories/); --out
defaults to the same folder, which then holds everything: trajectories/, tfds/, stats.json.
stats.json is the dataset's completion marker: the build stages tfds/ and stats.json beside
--out, then moves tfds/ in and stats.json last (vla_jax.data.staging), and every reader refuses
a folder without it, so an interrupted build is never read (and is simply rebuilt). A folder
that already holds a stats.json is refused unless --replace is given; the old dataset is then
replaced once the new one is complete. `--refresh-stats` instead recomputes an existing
dataset's stats.json with this code's statistics (same split, same chunk; for a dataset built by
older code) and replaces it atomically; tfds/ is left as it is.
`--file-format tfrecord` (needs TensorFlow) writes the build that tf.data readers such as OpenVLA's
and Octo's RLDS loaders read; training here reads the default `array_record` build.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from vla_jax.data.dataset import FILE_FORMATS, build_tfds, check_file_format, split_trajectories
from vla_jax.data.staging import exit_on_sigterm, staged_entries
from vla_jax.data.stats import STATS_FILE, compute_stats, write_stats
from vla_jax.data.trajectory import read_trajectory


def build_dataset(processed_dir, out_dir=None, *, val_fraction: float = 0.1, seed: int = 0,
                  chunk: int = 16, file_format: str = "array_record", replace: bool = False) -> dict:
    """Build the dataset folder; returns the statistics written to stats.json."""
    check_file_format(file_format)
    processed_dir = Path(processed_dir)
    out_dir = Path(out_dir) if out_dir is not None else processed_dir
    if (out_dir / STATS_FILE).exists() and not replace:
        raise FileExistsError(f"{out_dir / STATS_FILE}: field '--out': a dataset is already built there; expected "
                              f"a folder without {STATS_FILE} (pass --replace to rebuild it; the old one is kept "
                              f"until the new one is complete)")
    paths, trajectories = _read_trajectories(processed_dir)
    cameras = {t.cameras for t in trajectories}
    if len(cameras) != 1:
        raise ValueError(f"{processed_dir}: field 'cameras': trajectories disagree {sorted(cameras)}; expected one camera set")
    by_id = {p.stem: p for p in paths}
    split = split_trajectories(list(by_id), val_fraction, seed)
    stats = compute_stats(trajectories, {"seed": seed, "val_fraction": val_fraction, **split}, chunk=chunk)

    with staged_entries(out_dir, ("tfds", STATS_FILE), marker=STATS_FILE) as tmp:
        build_tfds({name: [by_id[i] for i in ids] for name, ids in split.items()}, cameras.pop(), tmp / "tfds",
                   file_format)
        write_stats(stats, tmp)
    return stats


def _read_trajectories(processed_dir: Path) -> tuple[list[Path], list]:
    paths = sorted((processed_dir / "trajectories").glob("*.h5"))
    if not paths:
        raise FileNotFoundError(f"{processed_dir / 'trajectories'}: field '--processed': no trajectory files; "
                                f"expected *.h5 written by `python -m vla_jax.data.postprocess`")
    return paths, [read_trajectory(p) for p in tqdm(paths, desc="reading trajectories", unit="file")]


def refresh_stats(processed_dir, out_dir=None) -> dict:
    """Recompute the dataset's stats.json (in `out_dir`, default `processed_dir`) from the
    trajectories in `processed_dir` with the split and chunk it records; returns the new statistics."""
    processed_dir = Path(processed_dir)
    path = (Path(out_dir) if out_dir is not None else processed_dir) / STATS_FILE
    try:
        old = json.loads(path.read_text())
        split, chunk = old["split"], int(old["chunk"])
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: field '--out': no {STATS_FILE}; expected a built dataset to refresh") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: fields 'split' and 'chunk': unreadable ({e!r}); expected the statistics "
                         f"written by `python -m vla_jax.data.build` (rebuild the dataset instead)") from None
    paths, trajectories = _read_trajectories(processed_dir)
    found, wanted = {p.stem for p in paths}, set(split["train"]) | set(split["val"])
    if found != wanted:
        raise ValueError(f"{processed_dir / 'trajectories'}: field '--processed': holds {len(found)} trajectories "
                         f"and {path} splits {len(wanted)}, differing in {sorted(found ^ wanted)[:3]}; expected "
                         f"the trajectories this dataset was built from")
    stats = compute_stats(trajectories, split, chunk=chunk)
    write_stats(stats, path.parent)
    return stats


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.data.build", description=__doc__.split("\n")[0])
    parser.add_argument("--processed", required=True, type=Path)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=16, help="action chunk used for the compact-action statistics")
    parser.add_argument("--file-format", choices=FILE_FORMATS, default="array_record",
                        help="tfrecord (needs TensorFlow) for tf.data readers; array_record to train here")
    parser.add_argument("--replace", action="store_true",
                        help="rebuild a dataset already built in --out (the old one kept until the new one is complete)")
    parser.add_argument("--refresh-stats", action="store_true",
                        help="recompute an existing dataset's stats.json with this code (same split and chunk)")
    args = parser.parse_args(argv)
    try:
        stats = (refresh_stats(args.processed, args.out) if args.refresh_stats else
                 build_dataset(args.processed, args.out, val_fraction=args.val_fraction, seed=args.seed,
                               chunk=args.chunk, file_format=args.file_format, replace=args.replace))
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    counts = stats["counts"]
    print(f"dataset: {counts['trajectories']} trajectories, {counts['frames']} frames "
          f"(train {len(stats['split']['train'])}, val {len(stats['split']['val'])}) in {args.out or args.processed}")
    return 0


if __name__ == "__main__":
    exit_on_sigterm()
    sys.exit(main())
