"""Atomic file writes: nothing half-written, ever.

Every file the project writes (reports, recorded runs, calibrations, edited configs, saved
views) goes through :func:`atomic_write`: the content is written to a temporary file in the
same directory, flushed to disk, optionally verified, then renamed over the target (rename
is atomic on POSIX), and the directory entry is synced. A crash leaves either the old file
or the new one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable, Optional, Union

Content = Union[str, bytes, Callable[[BinaryIO], None]]


def _default_mode(path: Path) -> int:
    """Keep the permission bits of the file being replaced; a new file gets 0666 & ~umask."""
    if path.exists():
        return path.stat().st_mode & 0o7777
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write(path: str | os.PathLike, content: Content, *, mode: Optional[int] = None,
                 verify: Optional[Callable[[Path], None]] = None) -> None:
    """Write ``content`` (text, bytes, or a function writing to a binary file) to ``path``.

    ``verify(tmp_path)`` may raise to abort: the target is then left untouched.
    """
    p = Path(path)
    file_mode = _default_mode(p) if mode is None else mode
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(content):
                content(f)
            else:
                f.write(content.encode("utf-8") if isinstance(content, str) else content)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode)
        if verify is not None:
            verify(Path(tmp))
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
