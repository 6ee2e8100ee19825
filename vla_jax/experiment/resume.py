"""What a run directory already holds, for `--resume`: is the run finished, and was it started
with the config now asked for.

A run is finished when every file its config makes it write exists (`run_outputs`): the offline
evaluation, one per held-out collaborator, the closed-loop one when `eval.closed_loop.n_worlds`
> 0, and the experiment's `baselines.json`. These are written atomically, so a file that exists is
whole; a run killed at any moment lacks at least one and is resumed, not skipped.

A run's `config.json` is the config it trains with. Running it again (resumed, or a finished
run that would be skipped) with another config is refused, the differing keys named, unless each is allowed explicitly (`--allow-change KEY`); an allowed change
is recorded in `config_changes.jsonl` (the checkpoint step it applies from, each key's old and new
value) and `config.json` then holds the config in effect.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping, Sequence

from vla_jax.atomic import write_json
from vla_jax.config.overrides import ConfigError, get_path, to_dict
from vla_jax.eval.config import CLOSED_LOOP_FILE
from vla_jax.experiment.config import RunConfig
from vla_jax.experiment.results import BASELINES_FILE, EVALUATION_DIR

CONFIG_FILE = "config.json"
CHANGES_FILE = "config_changes.jsonl"


def run_outputs(config: RunConfig, run_dir: str, exp_dir: str) -> list[str]:
    """Every file a finished run of `config` has written, as absolute paths."""
    names = ["offline", *(f"offline_val_{c}" for c in config.data.heldout_collaborators)]
    if config.eval.closed_loop.n_worlds:
        names.append(CLOSED_LOOP_FILE)
    return [os.path.join(run_dir, EVALUATION_DIR, f"{name}.json") for name in names] + [
        os.path.join(exp_dir, BASELINES_FILE)]


def is_finished(config: RunConfig, run_dir: str, exp_dir: str) -> bool:
    return all(os.path.exists(path) for path in run_outputs(config, run_dir, exp_dir))


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(tree, Mapping):
        return {prefix[:-1]: tree}
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        flat |= _flatten(value, f"{prefix}{key}.")
    return flat


def config_changes(recorded: Mapping[str, Any], config: RunConfig) -> dict[str, tuple[Any, Any]]:
    """{dotted key: (recorded value, new value)} for every key where the two configs differ."""
    old, new = _flatten(recorded), _flatten(to_dict(config))
    return {key: (old.get(key), new.get(key)) for key in sorted(set(old) | set(new)) if old.get(key) != new.get(key)}


def record_config(run_dir: str, config: RunConfig, allowed: Sequence[str] = (), from_step: int | None = None,
                  finished: bool = False) -> None:
    """Writes `config.json` for a new run; for an existing one checks the config against it
    (see the module docstring). Raises ConfigError naming the differing keys; a finished run,
    which is not run again, allows none."""
    for key in allowed:
        get_path(config, key)  # a typo in --allow-change is an error, not an allowance of nothing
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.exists(path):
        os.makedirs(run_dir, exist_ok=True)
        write_json(path, to_dict(config), indent=1)
        return
    try:
        with open(path, encoding="utf-8") as f:
            recorded = json.load(f)
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: cannot read the run's config ({err})") from None
    changes = config_changes(recorded, config)
    refused = [key for key in changes if finished or key not in allowed]
    if refused:
        listed = "; ".join(f"{key}: {changes[key][0]!r} -> {changes[key][1]!r}" for key in refused)
        hint = ("the run is finished and is not run again; choose another --workdir" if finished else
                f"resume with the run's values, or allow each with --allow-change {' '.join(refused)}")
        raise ConfigError(f"{run_dir}: the config differs from the run's {CONFIG_FILE} in {listed}; {hint}")
    if changes:
        record = {"from_step": from_step, "changes": {k: {"before": a, "after": b} for k, (a, b) in changes.items()}}
        with open(os.path.join(run_dir, CHANGES_FILE), "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
        write_json(path, to_dict(config), indent=1)
