"""A converted directory laid over an initialised model: every tensor shape-checked, a report kept.

`load_pretrained(DIR, abstract_params)` reads `DIR/params.safetensors` (written by
`python -m vla_jax.weights.convert`) against the shapes of the run's initialised parameters:
every parameter of the parts DIR provides (`model_config.json`'s kind) that is not one of the new
modules (LoRA, FiLM, the proprio projector and the heads, which keep their no-op or fresh
initialisation) must be there with its exact shape, or the run stops naming it. It returns the
tensors to lay over the initialised tree (`vla_jax.train.state.overlay_params`) and a
`WeightsReport`: what was loaded, what stays newly initialised, and which tensors went unused
(the source checkpoint's, from DIR/report.json, and converted ones the model has no place for).
A run writes the report to `<run>/weights_report.json` and prints its summary.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from flax import traverse_util

from vla_jax.models.trainable import is_trainable_path
from vla_jax.weights.architecture import KIND_PARTS, read_model_config
from vla_jax.weights.convert import PARAMS_FILE
from vla_jax.weights.safetensors_io import SafetensorsFile

WEIGHTS_REPORT_FILE = "weights_report.json"
CONVERSION_REPORT_FILE = "report.json"


@dataclasses.dataclass
class WeightsReport:
    weights: str  # the converted directory
    kind: str  # the checkpoint layout it was converted from
    loaded: list[str]  # our parameters taken from it
    initialised: list[str]  # our parameters that keep their initial values
    unused: list[str]  # tensors nothing reads: the source's (its names) and converted ones (our paths)

    def summary(self) -> str:
        return (f"weights {self.weights} ({self.kind}): loaded {len(self.loaded)}, newly initialised "
                f"{len(self.initialised)}, unused {len(self.unused)}")

    def write(self, run_dir: str | Path) -> Path:
        path = Path(run_dir) / WEIGHTS_REPORT_FILE
        path.write_text(json.dumps(dataclasses.asdict(self), indent=1))
        return path


def _source_unused(weights_dir: Path) -> list[str]:
    """The source tensors the conversion did not read (DIR/report.json's unused and unexpected)."""
    path = weights_dir / CONVERSION_REPORT_FILE
    if not path.is_file():
        return []
    report = json.loads(path.read_text())
    return sorted(report.get("unused", []) + report.get("unexpected", []))


def load_pretrained(weights_dir: str | Path, abstract_params: dict) -> tuple[dict, WeightsReport]:
    """(nested numpy tensors to overlay, report) for parameters shaped like `abstract_params`
    (e.g. `jax.eval_shape` of the model's init). Raises ValueError naming the first missing or
    mis-shaped parameter before anything is read."""
    weights_dir = Path(weights_dir)
    kind = read_model_config(weights_dir)["kind"]
    if not (weights_dir / PARAMS_FILE).is_file():
        raise FileNotFoundError(f"{weights_dir / PARAMS_FILE}: not found; expected the converted tensors")
    file = SafetensorsFile(weights_dir / PARAMS_FILE)
    ours = {"/".join(k): v.shape for k, v in traverse_util.flatten_dict(abstract_params).items()}
    theirs = set(file.keys())
    required = [path for path in ours
                if path.split("/")[0] in KIND_PARTS[kind] and not is_trainable_path(tuple(path.split("/")))]
    for path in sorted(theirs & set(ours)):
        if file.shape(path) != tuple(ours[path]):
            raise ValueError(f"{weights_dir / PARAMS_FILE}: parameter {path} has shape {file.shape(path)}; the "
                             f"run's model needs {tuple(ours[path])} (converted for another size?)")
    for path in required:
        if path not in theirs:
            raise ValueError(f"{weights_dir / PARAMS_FILE}: parameter {path} missing (the source has no tensor "
                             f"for it; see {CONVERSION_REPORT_FILE})")
    loaded = sorted(theirs & set(ours))
    tensors = traverse_util.unflatten_dict({tuple(k.split("/")): np.asarray(file.read(k)) for k in loaded})
    report = WeightsReport(
        weights=str(weights_dir), kind=kind, loaded=loaded,
        initialised=sorted(set(ours) - theirs),
        unused=_source_unused(weights_dir) + sorted(theirs - set(ours)))
    return tensors, report
