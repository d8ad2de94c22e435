"""stabledrive.outputs: atomic for regular files, write-through for streams, never destructive."""

from __future__ import annotations

import errno
import os
import re
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from stabledrive.outputs import (file_sha256, make_folder, make_symlink, open_output,
                                 output_folder, write_bytes, write_text)

SRC = Path(__file__).resolve().parents[1] / "src"


def _leftovers(folder: Path) -> list[str]:
    return sorted(name for name in os.listdir(folder) if name.startswith("."))


@pytest.fixture
def umask_027():
    previous = os.umask(0o027)
    yield
    os.umask(previous)


def test_absent_target_is_created_with_the_umask(tmp_path, umask_027) -> None:
    path = tmp_path / "new.txt"
    write_text(path, "hello")
    assert path.read_text() == "hello"
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert _leftovers(tmp_path) == []


def test_missing_parent_folders_are_created_with_the_umask(tmp_path, umask_027) -> None:
    write_bytes(tmp_path / "a" / "b" / "c.bin", b"x")
    for folder in (tmp_path / "a", tmp_path / "a" / "b"):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o750
    assert make_folder(tmp_path / "d") == tmp_path / "d"
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o750


def test_regular_target_is_replaced_and_keeps_its_mode(tmp_path) -> None:
    path = tmp_path / "old.txt"
    path.write_text("old")
    path.chmod(0o604)
    inode = path.stat().st_ino
    write_text(path, "new")
    assert path.read_text() == "new"
    assert path.stat().st_ino != inode  # renamed into place, not written in place
    assert stat.S_IMODE(path.stat().st_mode) == 0o604
    assert _leftovers(tmp_path) == []


def test_a_failure_keeps_the_old_content_and_removes_the_temporary(tmp_path) -> None:
    path = tmp_path / "old.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError), open_output(path) as handle:
        handle.write("half of the new")
        raise RuntimeError("interrupted")
    assert path.read_text() == "old"
    assert _leftovers(tmp_path) == []
    with pytest.raises(RuntimeError), open_output(tmp_path / "absent.txt") as handle:
        raise RuntimeError("interrupted")
    assert not (tmp_path / "absent.txt").exists()
    assert _leftovers(tmp_path) == []


def test_symlink_stays_a_link_and_its_target_gets_the_content(tmp_path) -> None:
    real = tmp_path / "real" / "file.txt"
    real.parent.mkdir()
    real.write_text("old")
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    chain = tmp_path / "chain.txt"
    chain.symlink_to(link)
    write_text(chain, "new")
    assert chain.is_symlink() and link.is_symlink()
    assert real.read_text() == "new" and not real.is_symlink()
    dangling = tmp_path / "dangling.txt"
    dangling.symlink_to(tmp_path / "real" / "later.txt")
    write_text(dangling, "made")
    assert dangling.is_symlink() and (tmp_path / "real" / "later.txt").read_text() == "made"
    assert _leftovers(tmp_path) == [] and _leftovers(real.parent) == []


def test_a_loop_of_links_is_refused(tmp_path) -> None:
    loop = tmp_path / "loop"
    loop.symlink_to(tmp_path / "loop")
    with pytest.raises(OSError) as caught:
        write_text(loop, "x")
    assert caught.value.errno == errno.ELOOP and caught.value.filename == str(loop)
    assert loop.is_symlink()


def test_fifo_is_written_through_and_stays_a_fifo(tmp_path) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    received: list[bytes] = []
    reader = threading.Thread(target=lambda: received.append(fifo.read_bytes()))
    reader.start()
    write_text(fifo, "through the pipe")
    reader.join(timeout=10)
    assert received == [b"through the pipe"]
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert _leftovers(tmp_path) == []


def test_dev_null_is_written_through(tmp_path) -> None:
    write_bytes("/dev/null", b"x" * 1000)
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    link = tmp_path / "null"
    link.symlink_to("/dev/null")
    write_text(link, "gone")
    assert link.is_symlink()


def test_dash_is_standard_output(capsys) -> None:
    write_text("-", "to stdout\n")
    assert capsys.readouterr().out == "to stdout\n"


def test_dev_full_raises_enospc_naming_the_path_and_stays_a_device(tmp_path) -> None:
    with pytest.raises(OSError) as caught:
        write_bytes("/dev/full", b"x" * 100_000)
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == "/dev/full"
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)


def test_folder_where_a_file_is_expected(tmp_path) -> None:
    folder = tmp_path / "folder"
    folder.mkdir()
    (folder / "inside").write_text("kept")
    with pytest.raises(IsADirectoryError) as caught:
        write_text(folder, "x")
    assert caught.value.filename == str(folder)
    assert (folder / "inside").read_text() == "kept" and _leftovers(folder) == []


def test_file_where_a_folder_is_expected(tmp_path) -> None:
    parent = tmp_path / "file"
    parent.write_text("kept")
    with pytest.raises(NotADirectoryError) as caught:
        write_text(parent / "x.json", "x")
    assert caught.value.filename == str(parent / "x.json")
    with pytest.raises(NotADirectoryError):
        make_folder(parent / "sub")
    with pytest.raises(NotADirectoryError):
        make_folder(parent)
    assert parent.read_text() == "kept"


_SIZE_LIMITED = """
import sys
from stabledrive.outputs import write_bytes
try:
    write_bytes(sys.argv[1], b"n" * 200_000)
except OSError as error:
    print(error.errno, error.filename, error.strerror)
"""


def test_a_file_size_limit_leaves_the_old_content(tmp_path) -> None:
    path = tmp_path / "limited.bin"
    path.write_bytes(b"old")
    # ulimit -f counts 1024-byte blocks; Python ignores SIGXFSZ, so the write fails with EFBIG.
    result = subprocess.run(
        ["bash", "-c", f'ulimit -f 50; exec "{sys.executable}" -c "$0" "$1"', _SIZE_LIMITED,
         str(path)], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(SRC)},
        timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split(maxsplit=2) == [str(errno.EFBIG), str(path), "File too large\n"]
    assert path.read_bytes() == b"old"
    assert _leftovers(tmp_path) == []


def test_output_folder_replaces_a_folder_whole(tmp_path, umask_027) -> None:
    target = tmp_path / "cache"
    with output_folder(target) as building:
        (building / "a").write_text("first")
    assert stat.S_IMODE(target.stat().st_mode) == 0o750  # not mkdtemp's 0700
    with pytest.raises(RuntimeError), output_folder(target) as building:
        (building / "a").write_text("half")
        raise RuntimeError("interrupted")
    assert (target / "a").read_text() == "first"
    with output_folder(target) as building:
        (building / "b").write_text("second")
    assert sorted(os.listdir(target)) == ["b"]
    assert _leftovers(tmp_path) == []
    (tmp_path / "file").write_text("kept")
    with pytest.raises(NotADirectoryError), output_folder(tmp_path / "file"):
        pass
    assert (tmp_path / "file").read_text() == "kept"


def test_file_sha256(tmp_path) -> None:
    path = tmp_path / "x"
    path.write_bytes(b"abc")
    assert file_sha256(path, chunk_bytes=2) == (
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad")


# Path.replace / Path.rename take one argument (str.replace takes two).
_WRITE_CALLS = re.compile(r"\bos\.replace\(|\bos\.rename\(|\.replace\([\w.]+\)|\.rename\(|"
                          r"\bmkstemp\(|\bmkdtemp\(|NamedTemporaryFile")


def test_every_writer_in_src_goes_through_outputs() -> None:
    package = SRC / "stabledrive"
    offenders = [f"{path.relative_to(package)}:{number}"
                 for path in sorted(package.rglob("*.py")) if path.name != "outputs.py"
                 for number, line in enumerate(path.read_text().splitlines(), 1)
                 if _WRITE_CALLS.search(line)]
    assert offenders == [], f"write through stabledrive.outputs instead: {offenders}"


def test_make_symlink_links_once_and_never_replaces(tmp_path) -> None:
    real = tmp_path / "real.jpg"
    real.write_bytes(b"jpeg")
    link = tmp_path / "a" / "b" / "link.jpg"
    assert make_symlink(link, real) == link and link.is_symlink() and link.read_bytes() == b"jpeg"
    assert make_symlink(link, real) == link  # the same link again: kept
    other = tmp_path / "other.jpg"
    other.write_bytes(b"other")
    with pytest.raises(FileExistsError) as error:
        make_symlink(link, other)
    assert error.value.filename == str(link) and link.resolve() == real
    with pytest.raises(FileExistsError):
        make_symlink(real, other)  # a file is never replaced by a link
    assert real.read_bytes() == b"jpeg"
    with pytest.raises(ValueError, match="absolute"):
        make_symlink(tmp_path / "relative.jpg", Path("real.jpg"))
