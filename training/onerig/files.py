"""Files written so that a kill at any moment leaves the old file or the new one, whole.

write_atomic puts the bytes in <name>.tmp beside the file, flushes them to the disk (fsync),
then moves the temporary file over the old one (os.replace: atomic on POSIX and Windows) and
syncs the folder, so the rename itself survives a crash. A writer killed part way leaves at
most a stale <name>.tmp, which the next write replaces. Where the old file is kept (`previous`)
it is linked there before the new one moves in, so the file's own name never goes missing.
"""
from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path


def write_atomic(path: str | Path, data: bytes, previous: str | Path | None = None,
                 stop_halfway: bool = False) -> None:
    """data -> path, atomically. previous: where the file it replaces is kept (a hard link made,
    then moved there, just before the new one moves in: at every moment `path` is the old file or
    the new one, whole; a copy where the file system has no hard links).
    stop_halfway (tests only): the process kills itself with SIGKILL after writing half of the
    temporary file, as a `kill -9` in the middle of the write would."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        if stop_halfway:
            f.write(data[:len(data) // 2])
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    if previous is not None and path.exists():
        previous = Path(previous)
        kept = previous.with_name(previous.name + ".tmp")
        kept.unlink(missing_ok=True)  # a stale one of a writer killed here
        try:
            os.link(path, kept)
        except OSError:
            shutil.copyfile(path, kept)
        os.replace(kept, previous)
        kept.unlink(missing_ok=True)  # rename does nothing when both already name one file (POSIX)
    os.replace(tmp, path)
    _sync_folder(path.parent)


def write_text_atomic(path: str | Path, text: str) -> None:
    write_atomic(path, text.encode())


def _sync_folder(folder: Path) -> None:
    """fsync a folder, so that renames in it are on the disk (POSIX; a no-op where folders cannot
    be opened, as on Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
