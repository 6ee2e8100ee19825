"""Files written whole or not at all: a reader (or a resumed run) sees the old content or the new,
never a half-written file left by a kill. And their reader: a JSON file missing or malformed is an
error naming the file and what it should hold."""

from __future__ import annotations

import json
import os
from pathlib import Path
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


def read_json(path: str | os.PathLike, expected: str) -> Any:
    """The JSON value in `path`. A missing file raises FileNotFoundError, an unreadable one ValueError,
    each naming the file and `expected` (what the file should be)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: field '<file>': missing; expected {expected}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: field '<file>': not valid JSON ({err}); expected {expected}") from None
