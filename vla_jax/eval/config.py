"""Configs of closed-loop evaluation. Frozen dataclasses of plain values, and nothing here imports
the simulator (MuJoCo) or the model, so a run config can hold them without pulling either in."""

from __future__ import annotations

import dataclasses

from vla_jax.config.overrides import from_dict, require
from vla_jax.control.chunking import ChunkingConfig
from vla_jax.control.planner import PlannerConfig

ENGINES = ("auto", "mujoco", "mjx")
CLOSED_LOOP_FILE = "closed_loop"  # <run>/evaluation/closed_loop.json


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """How the closed loop runs.

    engine: "mujoco" (C engine, CPU), "mjx", or "auto": MJX on a GPU, the C engine otherwise.
    render_size: camera resolution in pixels; use the recordings' (the data's sim_image_size), so
      the policy's transform resizes exactly as in training.
    grasp_distance: metres from the tool centre to a cube centre that count as holding it (the
      planner's grasp signal; the serve demo's value).
    max_steps: control steps before the rollout stops (0: the task's episode length); worlds still
      running then count as timed out.
    videos: how many episodes per (task, collaborator), its first worlds, are written as mp4 into
      video_dir.
    world_batch: worlds simulated and queried together. The worlds run in consecutive groups of
      exactly this many (the last group padded with worlds that are simulated and dropped), so
      every compiled program sees one batch shape and a world's outcome depends only on (policy,
      task, seed, collaborator, world index), not on n_worlds: float32 results of the policy and
      of the batched controller differ between batch shapes in the last bits, and a closed loop
      amplifies that into different outcomes. 0 runs all worlds as one batch (the fastest on a
      GPU, where thousands of worlds share one program; outcomes then depend on n_worlds).
    """

    engine: str = "auto"
    chunking: ChunkingConfig = ChunkingConfig()
    planner: PlannerConfig = PlannerConfig()
    render_size: int = 128
    grasp_distance: float = 0.05
    max_steps: int = 0
    videos: int = 0
    video_dir: str = ""
    world_batch: int = 8

    def __post_init__(self):
        if self.engine not in ENGINES:
            raise ValueError(f"RolloutConfig.engine must be one of {ENGINES}, got {self.engine!r}")
        if self.render_size < 8:
            raise ValueError(f"RolloutConfig.render_size must be >= 8 pixels, got {self.render_size}")
        if self.world_batch < 0:
            raise ValueError(f"RolloutConfig.world_batch must be >= 0 (0: all worlds at once), got {self.world_batch}")
        if self.grasp_distance <= 0 or self.max_steps < 0 or self.videos < 0:
            raise ValueError(
                f"RolloutConfig: grasp_distance must be > 0 (got {self.grasp_distance}), max_steps "
                f"(got {self.max_steps}) and videos (got {self.videos}) >= 0"
            )
        if self.videos and not self.video_dir:
            raise ValueError("RolloutConfig.videos > 0 needs a video_dir to write them to")


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
    """Which episodes a run is evaluated on closed loop (the same for every arm and baseline).

    n_worlds: episodes per (task, collaborator); 0 switches closed-loop evaluation off.
    tasks, collaborators: empty means the run's own (`resolve`): its training task, and its
      training plus held-out collaborators.
    """

    n_worlds: int = 8
    tasks: tuple[str, ...] = ()
    collaborators: tuple[str, ...] = ()
    seed: int = 0
    rollout: RolloutConfig = RolloutConfig()

    def __post_init__(self):
        if self.n_worlds < 0:
            raise ValueError(f"ClosedLoopConfig.n_worlds must be >= 0 (0: off), got {self.n_worlds}")

    def resolve(self, tasks: tuple[str, ...], collaborators: tuple[str, ...], render_size: int) -> "ClosedLoopConfig":
        """Fills the run's own tasks and collaborators where empty, and renders at its resolution."""
        return dataclasses.replace(
            self,
            tasks=self.tasks or tuple(tasks),
            collaborators=self.collaborators or tuple(dict.fromkeys(collaborators)),
            rollout=dataclasses.replace(self.rollout, render_size=render_size),
        )


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Offline evaluation on the validation trajectories, and closed-loop evaluation in simulated
    worlds after training (`closed_loop.n_worlds` 0: off; empty tasks/collaborators: the run's
    own task, and its training plus held-out collaborators; rendered at data.sim_image_size)."""

    max_frames: int = 4096  # frames of each evaluation split scored (all, when fewer)
    batch_size: int = 64
    closed_loop: ClosedLoopConfig = ClosedLoopConfig(n_worlds=0)

    def __post_init__(self):
        for name in ("max_frames", "batch_size"):
            require(self, name, getattr(self, name) >= 1, "an integer >= 1")


def checkpoint_closed_loop(meta: dict) -> ClosedLoopConfig:
    """The closed-loop evaluation a checkpoint's run was scored with (its ``meta`` entry
    ``closed_loop``, already resolved to the run's tasks, collaborators and camera resolution)."""
    if "closed_loop" not in meta:
        raise ValueError("checkpoint meta lacks 'closed_loop' (the experiment that trained it writes it)")
    return from_dict(ClosedLoopConfig, meta["closed_loop"], "checkpoint meta 'closed_loop'")
