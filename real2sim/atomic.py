"""Atomic file writes: readers never see a half-written file.

Data goes to a temporary sibling file, is flushed and fsynced, then renamed
over the target with ``os.replace`` (atomic on POSIX and Windows when both
paths are on the same filesystem, which a sibling guarantees).
"""

from __future__ import annotations

import os
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

__all__ = ["atomic_write_bytes", "atomic_open", "place_file", "temp_path_for"]


def temp_path_for(path: str | os.PathLike) -> Path:
    """Temporary sibling path used while writing ``path`` (unique per process and thread)."""
    path = Path(path)
    # The thread id keeps two threads of one process from sharing a temp file.
    return path.with_name(f"{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; not possible on Windows, so best effort.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", **open_kwargs) -> Iterator[IO]:
    """Yield a file open on a temp sibling of ``path``; rename over ``path`` on success, delete on error."""
    if not mode.startswith("w"):
        raise ValueError(f"atomic_open needs a write mode ('w', 'wb', ...), got {mode!r}")
    path = Path(path)
    tmp = temp_path_for(path)
    f = open(tmp, mode, **open_kwargs)
    try:
        yield f
        f.flush()
        os.fsync(f.fileno())
        f.close()
        os.replace(tmp, path)
    except BaseException:
        f.close()
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp sibling + fsync + os.replace)."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def place_file(source: str | os.PathLike, target: str | os.PathLike, copy: bool = False) -> None:
    """Hard-link (or, with copy or across filesystems, copy) source to target atomically, replacing what is there:
    a file later rewritten at target by an atomic write leaves source as it was."""
    target = Path(target)
    if not copy and target.is_file() and os.path.samefile(source, target):
        return  # linked already (a resumed job): renaming a link over another of the same file would do nothing
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = temp_path_for(target)
    temporary.unlink(missing_ok=True)
    if copy:
        shutil.copyfile(source, temporary)
    else:
        try:
            os.link(source, temporary)
        except OSError:  # another filesystem, or one without hard links
            shutil.copyfile(source, temporary)
    os.replace(temporary, target)
