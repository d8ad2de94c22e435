"""Every file stabledrive writes goes through here: atomic where that is safe, never destructive.

``open_output(path)`` picks how to write by what is at ``path``:

- nothing, or a regular file: a temporary file in the same folder, renamed over the target only
  after the last byte was written and fsynced (a crash, a full disk or a size limit leaves the
  old file or none, never half of one); missing parent folders are created;
- a symlink: followed; its target is written as above and the link stays a link;
- ``-``: standard output; a FIFO, character device or socket (``/dev/null``, ``/dev/full``, a
  pipe): written straight through, the node itself is left as it was;
- a folder, a file where a folder is expected, or any other node: an ``OSError`` naming
  ``path``, nothing written.

Every ``OSError`` that leaves this module names the path the caller gave (``error.filename``),
never a temporary name, so the CLI can say ``PATH: No space left on device`` in one line.
New files and folders get the permissions ``open()`` / ``mkdir`` give them (0666 / 0777 less
the umask), not ``mkstemp``'s 0600 / ``mkdtemp``'s 0700; a replaced file keeps its mode.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import secrets
import shutil
import stat
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Union

__all__ = ["PathLike", "STDOUT", "open_output", "write_text", "write_bytes", "write_figure",
           "make_folder", "make_symlink", "output_folder", "file_sha256"]

# typing.Union, not `|`: this alias is evaluated at import, and the agent path runs on 3.9.
PathLike = Union[str, "os.PathLike[str]"]

#: The path that means standard output.
STDOUT = "-"
#: How standard output is named in errors.
STDOUT_NAME = "<stdout>"
_HASH_CHUNK_BYTES = 1 << 20


def _os_error(code: int, path: PathLike, reason: str | None = None) -> OSError:
    """An ``OSError`` of the class ``code`` maps to (``IsADirectoryError``, ...) naming ``path``."""
    return OSError(code, reason or os.strerror(code), str(path))


def _named(error: OSError, path: PathLike) -> OSError:
    """``error`` as the same class, naming ``path`` (the caller's path, not a temporary one)."""
    if error.errno is None:
        return error
    return type(error)(error.errno, error.strerror, str(path))


@contextlib.contextmanager
def _errors_name(path: PathLike, *unnamed: PathLike) -> Iterator[None]:
    """Re-raise an ``OSError`` of the block that names no file (a failed write) or one of
    ``unnamed`` (a temporary file) as one that names ``path``; other errors pass unchanged."""
    hidden = {str(name) for name in unnamed}
    try:
        yield
    except OSError as error:
        if error.filename is not None and str(error.filename) not in hidden:
            raise
        raise _named(error, path) from None


def _is_stream_node(path: Path) -> bool:
    """True for a FIFO, character device or socket (symlinks followed): write through."""
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode) or stat.S_ISSOCK(mode)


def make_folder(path: PathLike) -> Path:
    """Create the folder ``path`` and its missing parents (umask honoured); return it.

    Raises:
        NotADirectoryError: ``path`` or one of its parents exists and is not a folder.
    """
    folder = Path(path)
    for ancestor in (folder, *folder.parents):
        if ancestor.exists():
            if not ancestor.is_dir():
                raise _os_error(errno.ENOTDIR, path)
            break
    with _errors_name(path):
        folder.mkdir(parents=True, exist_ok=True)
    return folder


def make_symlink(link: PathLike, target: PathLike) -> Path:
    """Make ``link`` a symbolic link to the absolute ``target`` (its folder created); return it.

    A link already there that points at ``target`` stays; anything else at ``link`` (a file, a
    folder, a link elsewhere) is never replaced.

    Raises:
        FileExistsError: ``link`` exists and is not a link to ``target`` (``filename`` = link).
        ValueError: ``target`` is not an absolute path (a relative link would depend on where
            ``link`` sits).
    """
    link, target = Path(link), Path(target)
    if not target.is_absolute():
        raise ValueError(f"make_symlink: target must be an absolute path, got {target}")
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return link
    if link.is_symlink() or link.exists():
        raise _os_error(errno.EEXIST, link, "exists and is not a link to " + str(target))
    make_folder(link.parent)
    with _errors_name(link):
        link.symlink_to(target)
    return link


def _regular_target(path: Path) -> Path:
    """``path`` with symlinks followed, its folder created; an error unless absent or regular."""
    target = Path(os.path.realpath(path))
    if target.is_symlink():  # realpath gives up on a loop of links
        raise _os_error(errno.ELOOP, path)
    if target.is_dir():
        raise _os_error(errno.EISDIR, path)
    if target.exists() and not target.is_file():
        raise _os_error(errno.EINVAL, path, "not a regular file, FIFO or character device "
                                            "(refusing to replace it)")
    try:
        make_folder(target.parent)
    except OSError as error:
        raise _named(error, path) from None
    return target


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (POSIX; some file systems refuse, which is harmless)."""
    if os.name != "posix":
        return
    with contextlib.suppress(OSError):
        descriptor = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(descriptor)
        finally:
            os.close(descriptor)


def _create_temporary(target: Path) -> tuple[int, Path]:
    """A new file beside ``target``, created 0666 less the umask (as ``open()`` would)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        temporary = target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(temporary, flags, 0o666), temporary
        except FileExistsError:
            continue


@contextlib.contextmanager
def open_output(path: PathLike, mode: str = "w", encoding: str = "utf-8") -> Iterator[IO]:
    """A writable file for ``path`` (``mode`` ``"w"`` text or ``"wb"`` binary), see module doc.

    The content becomes visible at a regular ``path`` only when the ``with`` block ends without
    an exception; on an exception the temporary file is removed and the old content stays.

    Raises:
        IsADirectoryError / NotADirectoryError / OSError: ``path`` cannot hold a file, or a
            write failed (``No space left on device``, ``File too large``); ``filename`` is
            ``path``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"open_output mode must be 'w' or 'wb' (got {mode!r})")
    binary = mode == "wb"
    file_encoding = None if binary else encoding
    if str(path) == STDOUT:
        stream: IO = sys.stdout.buffer if binary else sys.stdout
        with _errors_name(STDOUT_NAME):
            yield stream
            stream.flush()
        return
    path = Path(path)
    if _is_stream_node(path):
        with _errors_name(path), open(path, mode, encoding=file_encoding) as handle:
            yield handle
        return
    target = _regular_target(path)
    try:
        descriptor, temporary = _create_temporary(target)
    except OSError as error:  # e.g. a read-only folder: name the target, not the temporary
        raise _named(error, path) from None
    with _errors_name(path, temporary, target):
        try:
            with os.fdopen(descriptor, mode, encoding=file_encoding) as handle:
                yield handle
                handle.flush()
                os.fsync(handle.fileno())
            if target.exists():
                os.chmod(temporary, stat.S_IMODE(os.stat(target).st_mode))
            os.replace(temporary, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(temporary)
            raise
    _fsync_folder(target.parent)


def write_text(path: PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through ``open_output``."""
    with open_output(path, "w") as handle:
        handle.write(text)


def write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through ``open_output``."""
    with open_output(path, "wb") as handle:
        handle.write(data)


def write_figure(figure: Any, path: PathLike, dpi: int) -> None:
    """Save a matplotlib ``Figure`` as PNG at ``path`` through ``open_output`` (left open)."""
    with open_output(path, "wb") as handle:
        figure.savefig(handle, format="png", dpi=dpi)


@contextlib.contextmanager
def output_folder(path: PathLike) -> Iterator[Path]:
    """A new empty folder to fill; it replaces the folder ``path`` when the block succeeds.

    The folder is built beside ``path`` (0777 less the umask) and renamed into place at the
    end, so ``path`` is either the old complete folder or the new complete one; on an
    exception the new folder is removed. A symlink at ``path`` is followed.

    Raises:
        NotADirectoryError: ``path`` (or a parent) exists and is not a folder.
    """
    target = Path(os.path.realpath(path))
    if target.exists() and not target.is_dir():
        raise _os_error(errno.ENOTDIR, path)
    try:
        make_folder(target.parent)
    except OSError as error:
        raise _named(error, path) from None
    while True:
        building = target.with_name(f".{target.name}.building-{secrets.token_hex(6)}")
        try:
            building.mkdir()
            break
        except FileExistsError:
            continue
        except OSError as error:
            raise _named(error, path) from None
    try:
        yield building
        old = target.with_name(f".{target.name}.old-{secrets.token_hex(6)}")
        with _errors_name(path, building, target, old):
            if target.exists():
                os.replace(target, old)
            try:
                os.replace(building, target)
            except OSError:
                if old.exists():
                    os.replace(old, target)
                raise
        shutil.rmtree(old, ignore_errors=True)
        _fsync_folder(target.parent)
    finally:
        shutil.rmtree(building, ignore_errors=True)


def file_sha256(path: PathLike, chunk_bytes: int = _HASH_CHUNK_BYTES) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks of ``chunk_bytes``."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(chunk_bytes), b""):
            digest.update(chunk)
    return digest.hexdigest()
