"""Atomic result files: a reader (or a crash, or a stop) sees the old file or the new one, never a part of either.

Every result file of the project (``summary.json``, the sweep's ``sweep.json``/``.csv``/``.md`` and plots, the soak's
and the crosscheck's results, the compare tables, run plots) is written through :func:`replace_file`: the content
goes to a temporary file in the same folder (so the rename never crosses a file system), is flushed and
``fsync``-ed, then renamed over the target with :func:`os.replace` (atomic on POSIX), and the folder is ``fsync``-ed
so that the rename itself survives a power cut. If writing fails, the temporary file is removed and the old file is
untouched. The new file gets the old one's permission bits, or, for a new file, what ``open`` would give
(``0o666`` less the umask), not ``mkstemp``'s 0600.

Telemetry logs are not results: they are streams that must be readable while they grow and after a kill, so the
agent flushes them instead (:mod:`uav_agent.telemetry`, :mod:`uav_agent.mcap_log`).
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["replace_file", "write_bytes", "write_json", "write_text"]


def _umask() -> int:
    """The process umask, read without changing it where /proc allows (os.umask both sets and returns it)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    old = os.umask(0o022)
    os.umask(old)
    return old


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # some file systems cannot open or fsync a directory: the data is synced
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def replace_file(
    path: str | os.PathLike[str], *, binary: bool = False, encoding: str = "utf-8", newline: str | None = None
) -> Iterator[IO[Any]]:
    """A file handle whose content replaces ``path`` atomically when the ``with`` block ends without an exception
    (text, or bytes with ``binary``); on an exception ``path`` is left as it was and the exception propagates."""
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    try:
        mode = stat.S_IMODE(target.stat().st_mode)
    except OSError:
        mode = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{target.name}.", suffix=".tmp")
    try:
        fh: IO[Any]
        if binary:
            fh = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding=encoding, newline=newline)
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Replace ``path`` with ``data``, atomically (:func:`replace_file`)."""
    with replace_file(path, binary=True) as fh:
        fh.write(data)
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8") -> Path:
    """Replace ``path`` with ``text``, atomically (:func:`replace_file`)."""
    with replace_file(path, encoding=encoding) as fh:
        fh.write(text)
    return Path(path)


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2) -> Path:
    """Replace ``path`` with ``obj`` as JSON (and a final newline), atomically; the JSON is made before the file
    is touched, so an object that cannot be serialised leaves ``path`` as it was."""
    return write_text(path, json.dumps(obj, indent=indent) + "\n")
