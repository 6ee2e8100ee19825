"""Files written whole or not at all: a reader (or a resumed run) sees the old content or the new,
never a half-written file left by a kill."""

from __future__ import annotations

import json
import os
from typing import Any


def write_json(path: str | os.PathLike, data: Any, **dump_options: Any) -> None:
    """Writes `data` as JSON to `path` through a temporary file beside it and one rename."""
    path = os.fspath(path)
    temporary = f"{path}.tmp-{os.getpid()}"
    with open(temporary, "w", encoding="utf-8") as f:
        json.dump(data, f, **dump_options)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)
