"""Run a named experiment.

    python experiments/run.py --exp ablation_film
    python experiments/run.py --exp ablation_all --size tiny --seeds 2 --workdir /tmp/runs
    python experiments/run.py --exp ablation_film --set train.steps=300 --set train.optimizer.lr=5e-4
    python experiments/run.py --exp ablation_aux --sweep train.optimizer.lr=1e-3,3e-4 train.batch_size=8,16
    python experiments/run.py --list

Every option except --exp, --size, --seeds, --workdir and --resume is a dotted config key given
through --set (one value) or --sweep (comma-separated values, one run per point of the cartesian
product). The experiments live in experiments/registry.py, the arms and sizes in configs/.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from configs.arms import ARMS  # noqa: E402
from configs.sizes import SIZES  # noqa: E402
from experiments.registry import EXPERIMENTS  # noqa: E402
from vla_jax.config.overrides import ConfigError, expand_sweep, parse_assignments  # noqa: E402
from vla_jax.experiment.runner import Launch, plan, run_experiment  # noqa: E402
from vla_jax.train.step import initialize_multihost  # noqa: E402


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="experiments/run.py", description=__doc__.split("\n")[1].strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--exp", help="experiment name (see --list)")
    parser.add_argument("--size", choices=SIZES.names(), help="model size and run length (default: the experiment's)")
    parser.add_argument("--seeds", type=int, help="seeds per arm (default: the experiment's)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        nargs="+", help="override one config value (type-checked)")
    parser.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2", nargs="+",
                        help="sweep config values (cartesian product)")
    parser.add_argument("--workdir", default="runs", help="root of the run directories (default: runs)")
    parser.add_argument("--resume", action="store_true", help="continue unfinished runs from their checkpoints")
    parser.add_argument("--list", action="store_true", help="list experiments, arms and sizes")
    parser.add_argument("--dry-run", action="store_true", help="resolve and print every run's config, run nothing")
    return parser.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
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
            overrides=parse_assignments([item for group in args.overrides for item in group]),
            sweep=expand_sweep([item for group in args.sweep for item in group]),
        )
        runs = plan(experiment, ARMS, SIZES, launch)  # resolves every config before any work
        if args.dry_run:
            for label, config in runs:
                print(f"{label} seed {config.seed}: {config}")
            return 0
        initialize_multihost()
        print(f"results: {run_experiment(experiment, ARMS, SIZES, launch)}")
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (FileExistsError, FloatingPointError) as err:  # an unfinished run; a non-finite loss
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
