"""Run logging: `metrics.jsonl` (one JSON object per logged step), TensorBoard events, progress bar.

The progress bar has two phases: the first step (which compiles the train step, often most of a
short run) is shown on its own line with its duration, and the step bar starts after it, so its
rate and ETA are the average over the compiled steps only.

`metrics.jsonl` is the source of truth for tables, figures and notebooks: each line is
`{"step": int, "split": "train" | "val" | ..., "time": seconds since start, <metric>: float}`.
The TensorBoard writer mirrors the same scalars as `<split>/<metric>` tags.
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Any, Iterator, Mapping

import tqdm
from tensorboardX import SummaryWriter

METRICS_FILE = "metrics.jsonl"


class RunLogger:
    """Writes on one process only (`enabled`): in a multi-host run, process 0 logs."""

    def __init__(self, run_dir: str | os.PathLike, total_steps: int, start_step: int = 0,
                 desc: str = "train", enabled: bool = True):
        self.run_dir = os.fspath(run_dir)
        self.enabled = enabled
        os.makedirs(self.run_dir, exist_ok=True)
        self._jsonl = open(os.path.join(self.run_dir, METRICS_FILE), "a", encoding="utf-8") if enabled else None
        self._tb = SummaryWriter(os.path.join(self.run_dir, "tensorboard")) if enabled else None
        self._start = time.time()
        self._start_step = start_step
        self._total = total_steps
        self._desc = desc
        self._bar_options = dict(dynamic_ncols=True, disable=not enabled)
        self._compiling = tqdm.tqdm(total=1, desc=f"{desc}: step {start_step + 1} compiles the train step",
                                    bar_format="{desc}: {elapsed}", **self._bar_options)
        self._bar: tqdm.tqdm | None = None

    def log(self, step: int, split: str, metrics: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        values = {k: float(v) for k, v in metrics.items()}
        record = {"step": int(step), "split": split, "time": round(time.time() - self._start, 3), **values}
        self._jsonl.write(json.dumps(record) + "\n")
        self._jsonl.flush()
        for name, value in values.items():
            if math.isfinite(value):
                self._tb.add_scalar(f"{split}/{name}", value, int(step))

    def advance(self, n: int, loss: float | None = None) -> None:
        """Moves the bar by `n` steps; tqdm shows steps/s and the ETA, we add the loss."""
        postfix = {"loss": f"{loss:.4f}"} if loss is not None else None
        if self._bar is None:  # the compiling step has finished: its line keeps its duration
            self._compiling.update(1)
            self._compiling.close()
            # smoothing 0: the rate is the mean over the steps since this bar started, all compiled
            self._bar = tqdm.tqdm(total=self._total, initial=self._start_step + n, unit="step", mininterval=1.0,
                                  smoothing=0.0, postfix=postfix, desc=self._desc, **self._bar_options)
            return
        if postfix is not None:
            self._bar.set_postfix(postfix, refresh=False)
        self._bar.update(n)

    def write(self, message: str) -> None:
        tqdm.tqdm.write(message)

    def close(self) -> None:
        (self._bar or self._compiling).close()
        if self.enabled:
            self._tb.close()
            self._jsonl.close()


def read_metrics(run_dir: str | os.PathLike, split: str | None = None) -> list[dict[str, Any]]:
    """Every record of a run's `metrics.jsonl` (optionally one split), in file order.

    A resumed run appends; records of steps re-run after a resume replace the earlier ones.
    """
    path = os.path.join(os.fspath(run_dir), METRICS_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no metrics (has the run started?)")
    latest: dict[tuple[str, int], dict[str, Any]] = {}
    for line_number, line in enumerate(_lines(path), 1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{line_number}: not a JSON object ({err})") from None
        if split is None or record.get("split") == split:
            latest[(record["split"], record["step"])] = record
    return sorted(latest.values(), key=lambda r: (r["split"], r["step"]))


def _lines(path: str) -> Iterator[str]:
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.strip():
                yield line
