"""Files that appear whole or not at all: temporary file, fsync, rename, fsync of the folder."""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["write_atomic", "write_json_atomic", "fsync_dir", "tmp_name"]


def tmp_name(path: Path) -> Path:
    """The hidden temporary name ``path`` is written under before its rename (its suffix
    kept last: writers that pick the format by suffix still pick the right one)."""
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


def fsync_dir(folder: str | os.PathLike) -> None:
    """Make a rename or a new file in ``folder`` durable (ignored where unsupported)."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike, data: bytes | str, *, fsync: bool = True) -> Path:
    """Replace ``path`` by ``data`` atomically: a reader sees the old file or the new one,
    never a part; with ``fsync`` the new content is on disk when this returns. Raises
    OSError (the old file is then unchanged and the temporary file removed)."""
    path = Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    tmp = tmp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        view = memoryview(raw)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        if fsync:
            os.fsync(fd)
    except BaseException:
        os.close(fd)
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    os.close(fd)
    try:
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    if fsync:
        fsync_dir(path.parent)
    return path


def write_json_atomic(path: str | os.PathLike, obj: object, *, fsync: bool = True) -> Path:
    return write_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n",
                        fsync=fsync)
