"""The robot-side loop: proprio history, planner prompts and chunk playback, by hand."""

import numpy as np

from vla_jax.control.chunking import ChunkingConfig
from vla_jax.control.planner import PlannerConfig
from vla_jax.control.robot import RobotLoop

W, K, A, H = 2, 4, 23, 3
PLANNER = PlannerConfig(lift_height=0.2)


class Source:
    """Chunks whose every entry is 100 * (query step) + (chunk step): the action played tells which
    query it came from and how far into its chunk the broker is."""

    def __init__(self):
        self.calls = []

    def __call__(self, history, prompts):
        t = len(self.calls)
        self.calls.append((history.copy(), list(prompts)))
        issued = [0, 2, 4, 6][t]
        return np.broadcast_to((100.0 * issued + np.arange(K))[None, :, None], (W, K, A)).astype(np.float32)


def state(t):
    return np.full((W, A), float(t), np.float32)


def test_history_prompts_and_chunks_step_by_step():
    loop, source = RobotLoop(W, K, A, H, ChunkingConfig(mode="open_loop", execute_steps=2), PLANNER), Source()
    heights = np.array([[0.1, 0.1], [0.1, 0.1], [0.3, 0.1], [0.3, 0.3], [0.3, 0.3]])
    actions = [loop.step(state(t), heights[t], np.array([True, False]), source) for t in range(5)]
    # a chunk every 2 steps; each step plays its chunk's (t - issued)-th entry
    assert len(source.calls) == 3
    for t, action in enumerate(actions):
        issued = t - t % 2
        np.testing.assert_array_equal(action, np.full((W, A), 100.0 * issued + t - issued))
    # the history before step 2 repeats the first state; oldest first
    np.testing.assert_array_equal(source.calls[0][0], np.zeros((W, H, A)))
    np.testing.assert_array_equal(source.calls[1][0][0, :, 0], [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(source.calls[2][0][1, :, 0], [2.0, 3.0, 4.0])
    # world 0 holds a cube and rises above 0.2 m at step 2: pass from then on; world 1 never holds
    assert source.calls[0][1] == [PLANNER.pick_prompt] * 2
    assert source.calls[1][1] == [PLANNER.pass_prompt, PLANNER.pick_prompt]
    assert int(loop.planner_state.switch_step[0]) == 2 and int(loop.planner_state.switch_step[1]) == -1


def test_a_fixed_prompt_holds_and_reset_starts_over():
    loop, source = RobotLoop(W, K, A, H, ChunkingConfig(mode="open_loop", execute_steps=2), PLANNER, prompt="wave"), Source()
    for t in range(3):
        loop.step(state(t + 1), np.full(W, 0.5), np.ones(W, bool), source)
    assert [prompts for _, prompts in source.calls] == [["wave", "wave"]] * 2
    loop.reset()
    source = Source()
    first = loop.step(state(7), np.zeros(W), np.zeros(W, bool), source)
    np.testing.assert_array_equal(source.calls[0][0], np.full((W, H, A), 7.0))
    np.testing.assert_array_equal(first, np.zeros((W, A)))
