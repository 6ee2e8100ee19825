"""End-to-end latency and throughput of the model host, measured from the robot's side.

    python benchmarks/bench_serve.py --checkpoint DIR [--requests 200] [--clients 1,2,4,8]

Starts ``python -m vla_jax.serve`` on 127.0.0.1 as a separate process (as on a robot, the
client shares no interpreter with the model), then:

1. latency: one client sends ``--requests`` observations of the checkpoint's shapes one after
   another; p50/p95/p99 of the round trip and of its parts -- network (round trip minus the
   server's time: transfer plus msgpack on both sides), receive (server-side decode and
   validation), queue, preprocessing, model and decode;
2. throughput: C client processes (each its own robot) send requests back to back; requests per
   second over the wall time and the round-trip percentiles under that load.

Writes JSON (``--out``) and prints a markdown table for docs/PERFORMANCE.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing
import os
import platform
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vla_jax.inference.policy import warmup_observation
from vla_jax.serve.client import PolicyClient

STAGES = ("roundtrip_ms", "network_ms", "receive_ms", "queue_ms", "preprocess_ms", "model_ms", "decode_ms", "server_ms")
READY = re.compile(r"serving .* on (ws://\S+)")


def start_server(checkpoint: str, timeout_s: float) -> tuple[subprocess.Popen, str]:
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
    command = [sys.executable, "-m", "vla_jax.serve", "--checkpoint", checkpoint, "--port", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        lines.append(line)
        match = READY.search(line)
        if match:
            # keep draining the server's log, or a full pipe would block its event loop
            threading.Thread(target=lambda: collections.deque(process.stdout, maxlen=0), daemon=True).start()
            return process, match.group(1)
    process.kill()
    raise RuntimeError("the server did not start:\n" + "".join(lines[-30:]))


def observation(spec, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    obs = warmup_observation(spec)
    obs["images"] = {c: rng.integers(0, 256, img.shape, dtype=np.uint8) for c, img in obs["images"].items()}
    obs["proprio"] = obs["proprio"] + rng.normal(scale=0.01, size=obs["proprio"].shape).astype(np.float32)
    obs["prompt"] = obs["prompt"][0]
    return obs


def percentiles(values) -> dict:
    values = np.asarray(values, np.float64)
    return {f"p{q}": round(float(np.percentile(values, q)), 3) for q in (50, 95, 99)} | {"mean": round(float(values.mean()), 3)}


def _client_worker(uri: str, n_requests: int, seed: int, start_at: float, queue) -> None:
    with PolicyClient(uri, timeout_s=120) as client:
        obs = observation(client.metadata(), seed)
        client.infer(**obs)  # connection and first-message costs stay out of the measurement
        time.sleep(max(0.0, start_at - time.time()))
        roundtrips = [client.infer(**obs).timing["roundtrip_ms"] for _ in range(n_requests)]
    queue.put((time.time(), roundtrips))


def measure_throughput(uri: str, n_clients: int, n_requests: int) -> dict:
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    start_at = time.time() + 5.0  # all clients connected and warmed before the clock starts
    workers = [context.Process(target=_client_worker, args=(uri, n_requests, i, start_at, queue)) for i in range(n_clients)]
    for worker in workers:
        worker.start()
    results = [queue.get(timeout=600) for _ in workers]
    for worker in workers:
        worker.join(timeout=30)
    wall_s = max(end for end, _ in results) - start_at
    roundtrips = [r for _, rs in results for r in rs]
    return {"clients": n_clients, "requests": len(roundtrips), "wall_s": round(wall_s, 3),
            "requests_per_s": round(len(roundtrips) / wall_s, 2), "roundtrip_ms": percentiles(roundtrips)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--clients", default="1,2,4,8")
    parser.add_argument("--throughput-requests", type=int, default=30, help="requests per client in the throughput runs")
    parser.add_argument("--out", default="runs/bench/bench_serve.json")
    parser.add_argument("--start-timeout", type=float, default=600.0)
    args = parser.parse_args()

    process, uri = start_server(os.path.abspath(args.checkpoint), args.start_timeout)
    try:
        with PolicyClient(uri, timeout_s=120) as client:
            raw_meta = client.metadata_message
            spec = client.metadata()
            obs = observation(spec, 0)
            for _ in range(5):
                client.infer(**obs)
            timings = [client.infer(**obs).timing for _ in tqdm(range(args.requests), desc="latency")]
        latency = {stage: percentiles([t[stage] for t in timings]) for stage in STAGES}
        throughput = [measure_throughput(uri, int(c), args.throughput_requests)
                      for c in tqdm(args.clients.split(","), desc="throughput")]
    finally:
        process.terminate()
        process.wait(timeout=30)

    request_bytes = sum(img.nbytes for img in obs["images"].values()) + obs["proprio"].nbytes
    result = {
        "model_size": spec.model_size, "n_params": spec.n_params, "cameras": list(spec.cameras),
        "image_size": spec.image_size, "action_chunk": spec.action_chunk, "request_array_bytes": request_bytes,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "limits": raw_meta["limits"], "latency_ms": latency, "throughput": throughput,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)

    print(f"\nmodel {spec.model_size} ({spec.n_params:,} params), {len(spec.cameras)} cameras at {spec.image_size} px, "
          f"{request_bytes:,} array bytes per request\n")
    print("| stage | p50 ms | p95 ms | p99 ms |\n|---|---|---|---|")
    for stage in STAGES:
        p = latency[stage]
        print(f"| {stage.removesuffix('_ms')} | {p['p50']} | {p['p95']} | {p['p99']} |")
    print("\n| clients | requests/s | round trip p50 ms | p95 ms | p99 ms |\n|---|---|---|---|---|")
    for row in throughput:
        p = row["roundtrip_ms"]
        print(f"| {row['clients']} | {row['requests_per_s']} | {p['p50']} | {p['p95']} | {p['p99']} |")


if __name__ == "__main__":
    main()
