"""Loader throughput: frames/s of training batches from a synthetic dataset on this machine.

    python benchmarks/bench_loader.py [--record-size 224] [--image-size 224] [--batch-size 8]
                                      [--workers 2] [--batches 40] [--out runs/bench_loader.json]

Builds a dataset of synthetic recordings (4 cameras at --record-size) in a temporary folder,
then times `Loader` iteration after a warm-up batch (start-up reported separately). The number
goes to docs/PERFORMANCE.md.
"""

import argparse
import dataclasses
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from vla_jax.data.build import build_dataset
from vla_jax.data.loader import Loader, LoaderConfig
from vla_jax.data.postprocess import postprocess
from vla_jax.data.synthetic import write_synthetic_recording


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--record-size", type=int, default=224)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batches", type=int, default=40)
    parser.add_argument("--trajectories", type=int, default=6)
    parser.add_argument("--out", type=Path, default=Path("runs/bench_loader.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        for i in tqdm(range(args.trajectories), desc="synthetic recordings"):
            write_synthetic_recording(root / "raw" / f"ep{i}.h5", seed=i, duration_s=8.0,
                                      image_size=args.record_size, collaborator="AB"[i % 2])
        postprocess(root / "raw", root / "ds")
        build_dataset(root / "ds", val_fraction=0.0)
        config = LoaderConfig(batch_size=args.batch_size, image_size=args.image_size, workers=args.workers)
        start = time.perf_counter()
        loader = Loader(root / "ds", config)
        iterator = iter(loader)
        next(iterator)
        startup_s = time.perf_counter() - start
        start = time.perf_counter()
        for _ in tqdm(range(args.batches), desc="batches"):
            next(iterator)
        elapsed = time.perf_counter() - start
    result = {"frames_per_s": args.batches * args.batch_size / elapsed, "batches_per_s": args.batches / elapsed,
              "startup_s": startup_s, "dataset_frames": loader.num_frames, "cpu_count": os.cpu_count(),
              "processor": platform.processor() or platform.machine(), "python": platform.python_version(),
              "date": time.strftime("%Y-%m-%d"), "record_size": args.record_size,
              "config": {k: v for k, v in dataclasses.asdict(config).items() if k != "tokenizer_dir"}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
