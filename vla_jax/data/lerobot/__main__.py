"""LeRobot v3.0 export and import (docs/DATA.md section 5).

    python -m vla_jax.data.lerobot export --dataset DIR --out DIR
    python -m vla_jax.data.lerobot import --lerobot DIR --out DIR [--map MAPPING.json] \
        [--val-fraction 0.1] [--seed 0] [--chunk 16]

`export` writes a built dataset (`python -m vla_jax.data.build`) as a LeRobot folder; `import`
turns a LeRobot folder into a dataset folder that training reads (`data.root`-style: trajectories/,
tfds/, stats.json). --map says which LeRobot features are the arm pose, the hand joints, the
cameras and the prompt (vla_jax/data/lerobot/mapping.py); without it, the layout `export` writes.
Neither command overwrites an existing --out.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vla_jax.data.lerobot.export import export_lerobot
from vla_jax.data.lerobot.import_ import import_lerobot


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.data.lerobot", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="a built dataset -> a LeRobot v3.0 folder")
    export.add_argument("--dataset", required=True, type=Path, help="a folder with tfds/ and stats.json")
    export.add_argument("--out", required=True, type=Path, help="the LeRobot folder to create")
    imp = commands.add_parser("import", help="a LeRobot v3.x folder -> a dataset folder that trains here")
    imp.add_argument("--lerobot", required=True, type=Path, help="a folder with meta/info.json, data/, videos/")
    imp.add_argument("--out", required=True, type=Path, help="the dataset folder to create")
    imp.add_argument("--map", type=Path, default=None, help="JSON mapping of LeRobot features (default: export's layout)")
    imp.add_argument("--val-fraction", type=float, default=0.1)
    imp.add_argument("--seed", type=int, default=0)
    imp.add_argument("--chunk", type=int, default=16, help="action chunk used for the compact-action statistics")
    args = parser.parse_args(argv)
    try:
        print(_run(args))
        return 0
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def _run(args: argparse.Namespace) -> str:
    """Runs the command; returns its one-line summary."""
    if args.command == "export":
        info = export_lerobot(args.dataset, args.out)
        return f"lerobot: {info['total_episodes']} episodes, {info['total_frames']} frames at {info['fps']} Hz in {args.out}"
    stats = import_lerobot(args.lerobot, args.out, args.map, val_fraction=args.val_fraction, seed=args.seed,
                           chunk=args.chunk)
    counts = stats["counts"]
    return f"dataset: {counts['trajectories']} trajectories, {counts['frames']} frames in {args.out}"


if __name__ == "__main__":
    sys.exit(main())
