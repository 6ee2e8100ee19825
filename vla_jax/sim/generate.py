"""Generate demonstrations: the scripted teleoperator drives the simulated rig and every episode
is written as one raw HDF5 recording through the data pipeline's ``Recorder``.

    python -m vla_jax.sim.generate --task pick --episodes 24 --collaborator A --out data/raw/pick_A \
        [--preset paper] [--workers 2] [--image-size 128] [--seed 0] [--dart-noise 0.01]

Streams at their native rates (docs/DATA.md): robot state 100 Hz (the controller's rate here:
IK and actuator targets every 10 ms), teleoperator commands 50 Hz, the four cameras and the
collaborator's 3-D keypoints ~30 Hz (a frame is taken at the first state tick at or after each
1/30 s mark, with that tick's timestamp). Episodes that the teleoperator fails are retried with
the next seed and never written, so the folder holds demonstrations only; each file's
``extra_json`` has the seed, the attempt, the outcome and the task's prompts.
``--dart-noise`` records DART demonstrations (noise on the executed commands, clean labels).
``--preset paper`` sets the paper's counts and cube balance (pick: 60 per cube; pass: 200 red,
60 blue; pick_then_pass: 60 per cube). Episodes run in ``--workers`` processes (spawned: JAX
does not survive fork).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import multiprocessing
import os
import pathlib
import time

from vla_jax.rig import CAMERAS

PRESETS = {"pick": (60, 60), "pass": (200, 60), "pick_then_pass": (60, 60)}  # (red, blue) per task
STATE_HZ = 100.0
COMMAND_EVERY = 2  # state ticks per teleoperator command: 50 Hz
CAMERA_HZ = 30.0
HOLD_AFTER_SUCCESS_S = 1.0
MAX_ATTEMPTS = 5
# DART (Laskey et al. 2017): the executed command carries a smooth random offset of the tool
# position, an Ornstein-Uhlenbeck process of this time constant, while the recording keeps the
# teleoperator's own command as the label. The teleoperator's command is an absolute pose on its
# plan, so where the noise pushed the arm off the plan the label points back onto it: the data
# then show how to recover from the drift a learned policy's errors cause.
DART_TIME_CONSTANT_S = 0.5


def dart_offsets(rng, n_ticks: int, sigma: float, dt: float):
    """Tool-position offsets [n_ticks, 3] (metres): a stationary OU process of std ``sigma``."""
    import numpy as np

    decay = np.exp(-dt / DART_TIME_CONSTANT_S)
    offsets = np.zeros((n_ticks, 3))
    x = rng.normal(scale=sigma, size=3)
    for i in range(n_ticks):
        offsets[i] = x
        x = decay * x + rng.normal(scale=sigma * np.sqrt(1 - decay**2), size=3)
    return offsets


def episode_targets(task: str, episodes: int | None, preset: str | None) -> list[int]:
    """The indicated cube of every episode: the preset's balance, else alternating red/blue."""
    if preset == "paper":
        red, blue = PRESETS[task]
        return [0] * red + [1] * blue
    if preset is not None:
        raise ValueError(f"--preset: unknown preset {preset!r}; expected 'paper'")
    if episodes is None or episodes < 1:
        raise ValueError("--episodes: expected a positive integer (or --preset paper)")
    return [i % 2 for i in range(episodes)]


def _camera_specs(renderer, poses):
    return tuple(dataclasses.replace(renderer.intrinsics[name], world_from_camera=None if name.startswith("hand") else poses[name])
                 for name in CAMERAS)


class EpisodeRunner:
    """Per-process state: the environment, the teleoperator and the renderer, built once."""

    def __init__(self, task: str, collaborator: str, image_size: int, dart_noise: float = 0.0):
        import jax

        from vla_jax.sim.env import make_env
        from vla_jax.sim.render import SceneRenderer
        from vla_jax.sim.teleop import Teleop

        self.jax = jax
        self.env = make_env(task, collaborator, "mujoco", control_hz=STATE_HZ, threads=1)
        self.teleop = Teleop(self.env)
        self.renderer = SceneRenderer(self.env.model, image_size, image_size)
        self.dart_noise = dart_noise

    def simulate(self, seed: int, target: int, recorder_factory=None) -> dict:
        """Run one episode; with ``recorder_factory(meta) -> Recorder`` record it. Returns the outcome."""
        import numpy as np

        from vla_jax.data.recording import RecordingMeta

        jax, env = self.jax, self.env
        key = jax.random.key(seed)[None]
        state = env.reset(key, target=np.array([target]))
        params = self.teleop.init(jax.vmap(lambda k: jax.random.fold_in(k, 1))(key), state)
        self.renderer.set_pose(*(x[0] for x in env.scene_pose(state)))
        meta = RecordingMeta(
            task=env.task.name,
            prompt=env.task.prompts[0],
            target_cube=int(target),
            collaborator=env.identity.name,
            cameras=_camera_specs(self.renderer, self.renderer.camera_poses()),
            extra={"seed": seed, "prompts": list(env.task.prompts), "simulator": "vla_jax.sim (C MuJoCo)",
                   # The recorded commands are the labels: with DART noise the executed ones differed.
                   "dart_noise_m": self.dart_noise},
        )
        with contextlib.ExitStack() as stack:
            recorder = stack.enter_context(recorder_factory(meta)) if recorder_factory else None
            return self._run(state, params, recorder, np.random.default_rng(seed))

    def _run(self, state, params, recorder, rng) -> dict:
        import numpy as np

        from vla_jax.sim import tasks

        env = self.env
        next_frame, success_time, phase_switch, action = 0.0, None, None, None
        steps = int(round(env.task.episode_s * STATE_HZ))
        offsets = dart_offsets(rng, steps // COMMAND_EVERY + 1, self.dart_noise, COMMAND_EVERY / STATE_HZ)
        for tick in range(steps + 1):
            obs = {k: np.asarray(v[0]) for k, v in state.obs.items()}
            t = float(obs["time"])
            if recorder is not None:
                recorder.add_state(t, obs["proprio"][:3], obs["proprio"][3:7], obs["proprio"][7:])
                if t >= next_frame - 1e-9:
                    self.renderer.set_pose(*(x[0] for x in env.scene_pose(state)))
                    images = self.renderer.render_cameras()
                    poses = self.renderer.camera_poses()
                    for name, image in zip(CAMERAS, images):
                        pose = poses[name] if name.startswith("hand") else None
                        recorder.add_frame(name, t, image, world_from_camera=pose)
                    recorder.add_hand_keypoints(t, obs["keypoints"])
                    next_frame += 1.0 / CAMERA_HZ
            if phase_switch is None and int(obs["phase"]) == 1:
                phase_switch = t
            if success_time is None and bool(state.success[0]):
                success_time = t
            if tick == steps or (success_time is not None and t >= success_time + HOLD_AFTER_SUCCESS_S):
                break
            if tick % COMMAND_EVERY == 0:
                label = np.asarray(self.teleop(params, state), np.float64)
                if recorder is not None:
                    recorder.add_action(t, label[0])
                action = label.copy()
                action[0, :3] += offsets[tick // COMMAND_EVERY]
            state = env.step(state, action)
        failure = tasks.FAILURES[int(state.failure[0])]
        return {"success": success_time is not None, "failure": failure, "duration_s": t,
                "success_time": success_time, "phase_switch_time": phase_switch}


_RUNNER: EpisodeRunner | None = None


def _worker_init(task: str, collaborator: str, image_size: int, dart_noise: float = 0.0) -> None:
    global _RUNNER
    _RUNNER = EpisodeRunner(task, collaborator, image_size, dart_noise)


def _write_episode(job: tuple[int, int, int, str]) -> dict:
    """Record episode ``index`` (retrying failed seeds) to ``out/<task>_<collab>_<index>.h5``."""
    from vla_jax.data.recording import Recorder

    index, target, base_seed, out = job
    runner = _RUNNER
    path = pathlib.Path(out) / f"{runner.env.task.name}_{runner.env.identity.name}_{index:05d}.h5"
    tmp = path.with_suffix(".h5.tmp")
    for attempt in range(MAX_ATTEMPTS):
        seed = base_seed + index + 100_003 * attempt
        factory = lambda meta: Recorder(tmp, dataclasses.replace(meta, extra={**meta.extra, "attempt": attempt}))
        outcome = runner.simulate(seed, target, factory)
        if outcome["success"]:
            _annotate(tmp, outcome)
            os.replace(tmp, path)
            return dict(outcome, index=index, attempt=attempt, path=str(path))
        tmp.unlink()
    return dict(outcome, index=index, attempt=MAX_ATTEMPTS, path=None)


def _annotate(path: pathlib.Path, outcome: dict) -> None:
    """Add the outcome to the file's extra_json (known only once the episode has ended)."""
    import h5py

    with h5py.File(path, "a") as f:
        extra = json.loads(f.attrs.get("extra_json", "{}"))
        extra.update(outcome)
        f.attrs["extra_json"] = json.dumps(extra)


def generate(task: str, collaborator: str, out: pathlib.Path, targets: list[int], workers: int = 1,
             image_size: int = 128, seed: int = 0, dart_noise: float = 0.0) -> list[dict]:
    """Write one recording per entry of ``targets``; returns the per-episode outcomes.
    ``dart_noise``: std (metres) of the DART offset of the executed tool position (0: none)."""
    if not dart_noise >= 0:
        raise ValueError(f"dart_noise: expected metres >= 0, got {dart_noise}")
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    jobs = [(i, t, seed, str(out)) for i, t in enumerate(targets)]
    results = []
    if workers <= 1:
        _worker_init(task, collaborator, image_size, dart_noise)
        for job in tqdm(jobs, desc=f"{task}/{collaborator}", unit="episode"):
            results.append(_write_episode(job))
        return results
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init, initargs=(task, collaborator, image_size, dart_noise)) as pool:
        for result in tqdm(pool.imap_unordered(_write_episode, jobs), total=len(jobs), desc=f"{task}/{collaborator}", unit="episode"):
            results.append(result)
    return sorted(results, key=lambda r: r["index"])


def main(argv=None) -> int:
    from vla_jax.sim import collaborator as collaborator_module
    from vla_jax.sim import tasks

    parser = argparse.ArgumentParser(prog="python -m vla_jax.sim.generate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, choices=sorted(tasks.TASKS))
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--collaborator", default="A", choices=sorted(collaborator_module.IDENTITIES))
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--preset", default=None)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dart-noise", type=float, default=0.0,
                        help="std in metres of the DART offset of the executed tool position (labels stay clean)")
    args = parser.parse_args(argv)
    targets = episode_targets(args.task, args.episodes, args.preset)
    start = time.time()
    results = generate(args.task, args.collaborator, args.out, targets, args.workers, args.image_size, args.seed,
                       args.dart_noise)
    minutes = (time.time() - start) / 60
    written = sum(r["path"] is not None for r in results)
    retries = sum(r["attempt"] for r in results)
    print(json.dumps({"written": written, "requested": len(targets), "retried_seeds": retries,
                      "minutes": round(minutes, 2), "demos_per_minute": round(written / minutes, 2)}))
    return 0 if written == len(targets) else 1


if __name__ == "__main__":
    raise SystemExit(main())
