"""The training progress bar: compilation as its own phase, the ETA from the compiled steps only.

tqdm reads its clock from `tqdm.std.time`; a fake clock makes every duration exact.
"""

import tqdm.std

from vla_jax.train.logging import RunLogger, read_metrics


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def test_compilation_is_its_own_phase_and_the_eta_comes_from_the_steps_after_it(tmp_path, monkeypatch, capsys):
    clock = FakeClock()
    monkeypatch.setattr(tqdm.std, "time", clock)
    logger = RunLogger(tmp_path, total_steps=10, start_step=2, desc="run")
    clock.now += 100.0  # step 3 compiles for 100 s
    logger.advance(1, loss=0.5)
    for _ in range(4):  # steps 4..7 take 2 s each
        clock.now += 2.0
        logger.advance(1, loss=0.25)
    bar = logger._bar
    # 4 compiled steps in 8 s: 0.5 step/s, so the 3 steps left take 6 s. Counting the compiling
    # step would give 5 steps in 108 s and an ETA of 65 s.
    assert (bar.n, bar.initial) == (7, 3)
    assert str(bar).startswith("run:  70%") and "7/10 [00:08<00:06,  2.00s/step, loss=0.2500]" in str(bar)
    logger.log(7, "train", {"loss": 0.25})
    logger.close()
    err = capsys.readouterr().err
    assert "run: step 3 compiles the train step: 01:40" in err  # the phase's line keeps its duration
    (record,) = read_metrics(tmp_path)
    assert (record["step"], record["loss"]) == (7, 0.25)


def test_a_run_that_fails_while_compiling_closes_cleanly(tmp_path, capsys):
    logger = RunLogger(tmp_path, total_steps=5)
    logger.close()
    assert "step 1 compiles the train step" in capsys.readouterr().err
