"""Dataset folders written whole or not at all: staged beside their destination, published by rename.

A writer (post-processing, the dataset build, the experiments' simulator cache) fills a staging
folder `.<name>.tmp-<pid>-<random>` next to its destination and publishes it when finished:

- `staged(out)`: the finished folder becomes `out` by one rename. An existing `out` that holds
  anything is refused unless `replace=True`; then the old folder is moved aside
  (`.<name>.old-<pid>-<random>`), the new one moved in, and only then the old one deleted, so the
  old folder is never lost before the new one is complete.
- `staged_entries(out, names, marker)`: the finished entries are moved into an existing `out`
  (the build adds `tfds/` and `stats.json` to the post-processed folder), the marker file last;
  every reader checks the marker, so a folder without it is not a dataset, whatever else is there.

A writer killed with SIGKILL cannot clean up: it leaves its staging folder (or a moved-aside old
folder). The next writer to the same destination removes those of processes that no longer run,
and moves a moved-aside folder back where its replacement never arrived. CLIs turn SIGTERM into
an exit (`exit_on_sigterm`) so that a plain `kill` runs the clean-up at once.
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import signal
import sys
import tempfile
from pathlib import Path
from typing import Iterator

STAGING = "tmp"
ASIDE = "old"


def _prefix(out: Path, kind: str) -> str:
    return f".{out.name}.{kind}-{os.getpid()}-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_leftovers(out: Path) -> list[Path]:
    """Clear what killed writers to `out` left beside it; returns the paths removed or restored."""
    handled = []
    if not out.parent.is_dir():
        return handled
    for kind in (ASIDE, STAGING):  # a moved-aside folder is restored before anything is deleted
        for path in sorted(out.parent.glob(f"{glob.escape(f'.{out.name}.{kind}-')}*-*")):
            pid = path.name[len(f".{out.name}.{kind}-"):].split("-", 1)[0]
            if not pid.isdigit() or _pid_alive(int(pid)):
                continue
            if kind == ASIDE and not out.exists():
                os.replace(path, out)  # its replacement never arrived: the old folder is still the dataset
                done = f"moved back to {out}"
            else:
                shutil.rmtree(path, ignore_errors=True)
                done = "removed"
            print(f"{path}: {done} (left by an interrupted run, process {pid})", file=sys.stderr)
            handled.append(path)
    return handled


def _new_staging(out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=_prefix(out, STAGING)))
    tmp.chmod(0o755)  # mkdtemp's 0700 would become the published folder's mode
    return tmp


def refuse_existing(out: Path, replace: bool, flag: str = "--replace") -> None:
    """Raise FileExistsError if `out` holds anything and `replace` is off (called before any work)."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: field '--out': a file is there; expected a folder or nothing")
    if not replace and out.is_dir() and any(out.iterdir()):
        raise FileExistsError(f"{out}: field '--out': the folder is not empty; expected a new or empty folder "
                              f"(pass {flag} to replace it once the new one is complete)")


@contextlib.contextmanager
def staged(out: Path, replace: bool = False) -> Iterator[Path]:
    """Yields an empty staging folder; on normal exit it becomes `out` (see the module docstring)."""
    out = Path(out)
    refuse_existing(out, replace)
    remove_leftovers(out)
    tmp = _new_staging(out)
    try:
        yield tmp
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        if out.exists():
            aside = Path(tempfile.mkdtemp(dir=out.parent, prefix=_prefix(out, ASIDE)))
            os.replace(out, aside)  # onto the empty folder mkdtemp made: the name stays reserved
            os.replace(tmp, out)
            shutil.rmtree(aside)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


@contextlib.contextmanager
def staged_entries(out: Path, names: tuple[str, ...], marker: str) -> Iterator[Path]:
    """Yields an empty staging folder to hold `names` (the last of them `marker`); on normal exit
    each is moved into `out`, replacing an entry of that name, the marker first removed and last
    moved in. The caller decides beforehand whether an existing marker may be replaced."""
    out = Path(out)
    if names[-1] != marker:
        raise ValueError(f"staged_entries: the marker {marker!r} must be the last of {names}")
    remove_leftovers(out)
    tmp = _new_staging(out)
    try:
        yield tmp
        missing = [n for n in names if not (tmp / n).exists()]
        if missing:
            raise FileNotFoundError(f"{tmp}: staged entries {missing} were not written")
        out.mkdir(parents=True, exist_ok=True)
        (out / marker).unlink(missing_ok=True)  # from here on, readers see no dataset until the end
        for name in names:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(tmp / name, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def exit_on_sigterm() -> None:
    """Make SIGTERM raise SystemExit, so `finally` blocks remove staging folders (called by the
    CLIs' `__main__` blocks only: a library call must not change its host's signal handling)."""
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
