"""Making run folders: a new time-stamped one per start, or a given one that must be empty.

``new_run_dir(parent)`` makes ``parent/<UTC yyyymmdd-hhmmss>`` (``-2``, ``-3``, ... when two
starts share a second) with ``mkdir``, which fails rather than reuse a folder, so a run is
never overwritten however often a service restarts. ``claim_run_dir(path)`` takes ``path``
itself and refuses it if it holds anything. ``point_latest(run_dir)`` points the symbolic
link ``parent/latest`` at the newest run (replaced atomically).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from bevhil.rundir.layout import LATEST, RunDirError

log = logging.getLogger(__name__)

__all__ = ["new_run_dir", "claim_run_dir", "point_latest", "release_if_unused", "stamp"]


def stamp(t: float | None = None) -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if t is None else t))


def _listing(path: Path) -> str:
    names = sorted(os.listdir(path))
    shown = ", ".join(names[:3])
    return shown + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def new_run_dir(parent: str | os.PathLike, *, what: str = "--record-in",
                t: float | None = None) -> Path:
    """A new, empty run folder inside ``parent`` (made if missing), named by the UTC time."""
    parent = Path(parent)
    if parent.exists() and not parent.is_dir():
        raise RunDirError(f"{what} {parent}: expected a folder for run folders, but got a file")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirError(f"{what} {parent}: expected a folder bevhil can create, but got "
                          f"{exc.strerror or exc}") from None
    base = stamp(t)
    for i in range(1, 1000):
        path = parent / (base if i == 1 else f"{base}-{i}")
        try:
            os.mkdir(path)
        except FileExistsError:
            continue
        except OSError as exc:
            raise RunDirError(f"{what} {parent}: expected a writable folder, but got "
                              f"{exc.strerror or exc}") from None
        return path
    raise RunDirError(f"{what} {parent}: expected a free run folder name for {base}, but got "
                      f"999 taken")


def claim_run_dir(path: str | os.PathLike, *, what: str = "--record") -> Path:
    """``path`` as a run folder: made if missing; refused if it holds anything (an earlier
    run is never overwritten)."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise RunDirError(f"{what} {path}: expected a new or empty folder, but got a file")
        if os.listdir(path):
            raise RunDirError(
                f"{what} {path}: expected a new or empty folder, but got one holding "
                f"{_listing(path)} (a run is never overwritten; --record-in "
                f"{path.parent} makes a new folder per start)")
        return path
    try:
        path.mkdir(parents=True)
    except FileExistsError:
        return claim_run_dir(path, what=what)
    except OSError as exc:
        raise RunDirError(f"{what} {path}: expected a folder bevhil can create, but got "
                          f"{exc.strerror or exc}") from None
    return path


def point_latest(run_dir: str | os.PathLike) -> Path | None:
    """Point ``<parent>/latest`` at ``run_dir`` (relative link, replaced atomically). A
    failure is logged, never raised: the run itself goes on."""
    run_dir = Path(run_dir)
    link = run_dir.parent / LATEST
    tmp = run_dir.parent / f".{LATEST}.tmp-{os.getpid()}"
    try:
        if link.exists() and not link.is_symlink():
            log.warning("%s exists and is not a symbolic link: left alone", link)
            return None
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(run_dir.name, tmp)
        os.replace(tmp, link)
        return link
    except OSError as exc:
        log.warning("%s: could not point it at %s: %s", link, run_dir.name, exc)
        return None


def release_if_unused(path: str | os.PathLike) -> None:
    """Remove a run folder nothing was written to (a start that failed before recording)."""
    try:
        os.rmdir(path)
    except OSError:
        pass
