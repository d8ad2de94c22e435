"""Every file stabledrive writes goes through here: atomic where that is safe, never destructive.

``open_output(path)`` picks how to write by what is at ``path``:

- nothing, or a regular file: a temporary file in the same folder, renamed over the target only
  after the last byte was written and flushed (a crash leaves the old file or none, never half);
- a symlink: followed; its target is written as above and the link stays a link;
- ``-``: standard output; a FIFO, character device or socket (``/dev/null``, a pipe): written
  straight through, the node itself is left as it was;
- a folder or anything else: ``IsADirectoryError`` / ``OSError`` naming the path, nothing written.

New files get the permissions ``open()`` would give them (0666 less the umask), not
``mkstemp``'s 0600, so colleagues on a shared machine can read the results.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import stat
import sys
import tempfile
import threading
from pathlib import Path
from typing import IO, Iterator, Union

__all__ = ["PathLike", "STDOUT", "open_output", "write_text", "write_bytes", "file_sha256",
           "current_umask"]

PathLike = Union[str, "os.PathLike[str]"]

#: The path that means standard output.
STDOUT = "-"

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask (read by setting and restoring it, under a lock)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _stream_node(path: Path) -> bool:
    """True for a FIFO, character device or socket: write through, never replace."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode) or stat.S_ISSOCK(mode)


def _regular_target(path: Path) -> Path:
    """``path`` with symlinks followed; an error when it is neither absent nor a regular file."""
    target = Path(os.path.realpath(path))
    if target.exists() and not target.is_file():
        if target.is_dir():
            raise IsADirectoryError(f"{path}: is a directory, expected a file")
        raise OSError(f"{path}: is not a regular file (refusing to replace it)")
    if not target.parent.is_dir():
        if target.parent.exists():
            raise NotADirectoryError(f"{path}: {target.parent} is not a directory")
        raise FileNotFoundError(f"{path}: folder {target.parent} does not exist")
    return target


@contextlib.contextmanager
def open_output(path: PathLike, mode: str = "w", encoding: str = "utf-8") -> Iterator[IO]:
    """A writable file for ``path`` (``mode`` ``"w"`` text or ``"wb"`` binary), see module doc.

    The content becomes visible at ``path`` only when the ``with`` block ends without an
    exception; on an exception the temporary file is removed and the old content stays.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"open_output mode must be 'w' or 'wb' (got {mode!r})")
    binary = mode == "wb"
    if str(path) == STDOUT:
        stream: IO = sys.stdout.buffer if binary else sys.stdout
        yield stream
        stream.flush()
        return
    path = Path(path)
    if _stream_node(path):
        with open(path, mode, **({} if binary else {"encoding": encoding})) as handle:
            yield handle
        return
    target = _regular_target(path)
    fd, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        handle = os.fdopen(fd, mode, **({} if binary else {"encoding": encoding}))
        with handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        if target.exists():
            os.chmod(temporary, stat.S_IMODE(os.stat(target).st_mode))
        else:
            os.chmod(temporary, 0o666 & ~current_umask())
        os.replace(temporary, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


def write_text(path: PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through ``open_output``."""
    with open_output(path, "w") as handle:
        handle.write(text)


def write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through ``open_output``."""
    with open_output(path, "wb") as handle:
        handle.write(data)


def file_sha256(path: PathLike, chunk_bytes: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(chunk_bytes), b""):
            digest.update(chunk)
    return digest.hexdigest()

