"""Physics and rendering throughput of the simulated rig; writes JSON (numbers go to
docs/PERFORMANCE.md).

    python benchmarks/bench_sim.py --worlds 1 64 512 --out runs/bench_sim.json

- MJX: ``jit(vmap(fori_loop(mjx.step)))`` with the model closed over, one policy step (50
  physics steps) per call, zero controls around the reset configuration (the cubes rest on the
  table, so the explicit contact pairs are live). Compile time is reported apart.
- C MuJoCo: ``mujoco.rollout`` of the same model over the same batch on a thread pool.
- Rendering: ``mujoco.Renderer`` at --image-size, the four cameras, shadows/reflections off.
The XLA CPU flags of ENVIRONMENT.md are set here before JAX loads (they make MJX 5-40x faster
on the CPU and avoid a batched-Cholesky deadlock at >= 512 worlds), for the pinned jaxlib 0.10
only: jaxlib 0.11 (the GPU image's) no longer knows them and would abort.
"""

from __future__ import annotations

import importlib.metadata
import os

if importlib.metadata.version("jaxlib").startswith("0.10."):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false --xla_cpu_enable_concurrency_optimized_scheduler=false"
    ).strip()

import argparse
import json
import pathlib
import platform
import time

import jax
import numpy as np


def bench_mjx(worlds: int, calls: int) -> dict:
    from vla_jax.sim.env import Env

    env = Env("pick", "A", "mjx")
    engine = env.engine
    keys = jax.random.split(jax.random.key(0), worlds)
    qpos, ctrl, info = jax.vmap(env._initial_world)(keys, -np.ones(worlds, np.int32))
    pos, quat = env._mocap_at(info, np.zeros(worlds))
    init = jax.jit(jax.vmap(engine.init))
    advance = jax.jit(jax.vmap(lambda d, c, p, q: engine.advance(d, c, p, q, env.nstep)))
    data = init(qpos, ctrl, pos, quat)
    start = time.perf_counter()
    jax.block_until_ready(advance(data, ctrl, pos, quat))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(calls):
        data = advance(data, ctrl, pos, quat)
    jax.block_until_ready(data)
    elapsed = time.perf_counter() - start
    return {"world_steps_per_s": worlds * env.nstep * calls / elapsed, "compile_s": compile_s, "finite": bool(np.isfinite(np.asarray(data.qpos)).all())}


def bench_c(worlds: int, calls: int) -> dict:
    from vla_jax.sim.env import Env

    env = Env("pick", "A", "mujoco")
    keys = jax.random.split(jax.random.key(0), worlds)
    state = env.reset(keys)
    ctrl, pos, quat = env._pre(state.obs, state.info, state.obs["proprio"])
    ctrl, pos, quat = np.asarray(ctrl), np.asarray(pos), np.asarray(quat)
    physics = state.physics
    start = time.perf_counter()
    for _ in range(calls):
        physics = env.engine.advance(physics, ctrl, pos, quat, env.nstep)
    elapsed = time.perf_counter() - start
    return {"world_steps_per_s": worlds * env.nstep * calls / elapsed, "threads": len(env.engine._datas)}


def bench_render(size: int, frames: int) -> dict:
    from vla_jax.sim.env import Env
    from vla_jax.sim.render import SceneRenderer

    env = Env("pick", "A", "mujoco")
    state = env.reset(jax.random.split(jax.random.key(0), 1))
    renderer = SceneRenderer(env.model, size, size)
    renderer.set_pose(*(x[0] for x in env.scene_pose(state)))
    renderer.render_cameras()
    start = time.perf_counter()
    for _ in range(frames):
        renderer.render_cameras()
    elapsed = time.perf_counter() - start
    renderer.close()
    return {"camera_images_per_s": 4 * frames / elapsed, "image_size": size}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--worlds", type=int, nargs="*", default=[1, 64, 512])
    parser.add_argument("--calls", type=int, default=5)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--skip-mjx", action="store_true")
    parser.add_argument("--skip-render", action="store_true", help="physics only (a machine without EGL)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/bench_sim.json"))
    args = parser.parse_args()
    if not args.skip_render:  # mujoco reads it when first imported (lazily, below); EGL is offscreen
        os.environ.setdefault("MUJOCO_GL", "egl")
    results = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
               "jax_backend": jax.default_backend(), "load_avg": os.getloadavg()[0]}
    if not args.skip_render:
        results["render"] = bench_render(args.image_size, 50)
        print("render", results["render"], flush=True)
    for worlds in args.worlds:
        results[f"c_mujoco/{worlds}"] = bench_c(worlds, args.calls)
        print("c_mujoco", worlds, results[f"c_mujoco/{worlds}"], flush=True)
        if not args.skip_mjx:
            results[f"mjx/{worlds}"] = bench_mjx(worlds, args.calls)
            print("mjx", worlds, results[f"mjx/{worlds}"], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
