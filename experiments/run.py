"""Run a named experiment.

    python experiments/run.py --exp ablation_film
    python experiments/run.py --exp ablation_all --size tiny --seeds 2 --workdir /tmp/runs
    python experiments/run.py --exp ablation_film --set train.steps=300 --set train.optimizer.lr=5e-4
    python experiments/run.py --exp ablation_aux --sweep train.optimizer.lr=1e-3,3e-4 train.batch_size=8,16
    python experiments/run.py --list
    python experiments/run.py --list-keys [--exp ablation_film] [--size tiny]

Every option except --exp, --size, --seeds, --workdir, --resume, --allow-change and the
listings is a dotted config key given through --set (one value) or --sweep (comma-separated
values, one run per point of the cartesian product); --list-keys prints every key with its type
and value. A run directory keeps the config it was started with: --resume with another is
refused, naming the differing keys, unless each is given to --allow-change. The experiments
live in experiments/registry.py, the arms and sizes in configs/.
"""

from __future__ import annotations

import argparse
import sys

from configs.arms import ARMS
from configs.sizes import SIZES
from experiments.registry import EXPERIMENTS
from vla_jax.config.overrides import ConfigError, describe_keys, expand_sweep, key_table, parse_assignments
from vla_jax.experiment.runner import Launch, plan, run_experiment
from vla_jax.experiment.spec import DEFAULT_SIZE, default_run_config, finalize
from vla_jax.train.checkpoint import CheckpointError
from vla_jax.train.step import initialize_multihost


def default_config(size: str | None):
    """The RunConfig defaults at a size preset, before any experiment's overrides."""
    return finalize(default_run_config("", "", 0, SIZES.get(size or DEFAULT_SIZE)))


def parse_args(argv):
    sections = dict.fromkeys(key.split(".")[0] for key, _, _ in describe_keys(default_config(None)) if "." in key)
    epilog = f"{__doc__}\nConfig sections: {', '.join(sections)} (--list-keys for their keys).\n"
    parser = argparse.ArgumentParser(prog="experiments/run.py", description=__doc__.split("\n")[1].strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=epilog)
    parser.add_argument("--exp", help="experiment name (see --list)")
    parser.add_argument("--size", choices=SIZES.names(), help="model size and run length (default: the experiment's)")
    parser.add_argument("--seeds", type=int, help="seeds per arm (default: the experiment's)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        nargs="+", help="override one config value (type-checked)")
    parser.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2", nargs="+",
                        help="sweep config values (cartesian product)")
    parser.add_argument("--workdir", default="runs", help="root of the run directories (default: runs)")
    parser.add_argument("--resume", action="store_true", help="continue unfinished runs from their checkpoints")
    parser.add_argument("--allow-change", dest="allow_changes", action="append", default=[], metavar="KEY", nargs="+",
                        help="a config key an existing run may change (recorded in its config_changes.jsonl)")
    parser.add_argument("--list", action="store_true", help="list experiments, arms and sizes")
    parser.add_argument("--list-keys", action="store_true",
                        help="list every config key --set accepts, by section, with its type and value "
                             "(the defaults, or --exp's first run at --size with --set applied)")
    parser.add_argument("--dry-run", action="store_true", help="resolve and print every run's config, run nothing")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list_keys and not args.exp:
        print(key_table(default_config(args.size)))
        return 0
    if args.list or not args.exp:
        print("experiments:")
        for name in EXPERIMENTS:
            print(f"  {name:22s} {EXPERIMENTS.get(name).description}")
        print("arms:   " + ", ".join(ARMS.names()))
        print("sizes:  " + ", ".join(SIZES.names()))
        return 0 if args.list else 2
    try:
        experiment = EXPERIMENTS.get(args.exp)
        launch = Launch(
            size=args.size, seeds=args.seeds, workdir=args.workdir, resume=args.resume,
            allow_changes=tuple(key for group in args.allow_changes for key in group),
            overrides=parse_assignments([item for group in args.overrides for item in group]),
            sweep=expand_sweep([item for group in args.sweep for item in group]),
        )
        runs = plan(experiment, ARMS, SIZES, launch)  # resolves every config before any work
        if args.list_keys:
            label, config = runs[0]
            print(f"{label} seed {config.seed} at size {config.size}:\n{key_table(config)}")
            return 0
        if args.dry_run:
            for label, config in runs:
                print(f"{label} seed {config.seed}: {config}")
            return 0
        initialize_multihost()
        print(f"results: {run_experiment(experiment, runs, launch)}")
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    # A run that cannot go on as asked (an unfinished run without --resume, a corrupted
    # checkpoint, a non-finite loss) or a folder that cannot be written or read.
    except (CheckpointError, FloatingPointError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
