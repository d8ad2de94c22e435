"""Freed CPU memory stays in the process: a block freed and allocated again takes no page
faults (glibc), where by default it is mapped afresh and faulted in page by page."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

from stabledrive.training.host_memory import keep_freed_memory

# A fresh interpreter (the thresholds glibc starts with) allocates a 16 MiB block, writes every
# page, frees it, and does so again; it prints the minor page faults of the second block.
_SECOND_BLOCK_FAULTS = """
import json, resource
from stabledrive.training.host_memory import keep_freed_memory
kept = keep_freed_memory()
size, page = 16 * 2**20, 4096

def allocate_and_touch():
    block = bytearray(size)
    block[::page] = b"\\x01" * (size // page)
    return block

block = allocate_and_touch()
del block
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
block = allocate_and_touch()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"kept": kept, "faults": faults}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="glibc's malloc only")
def test_a_freed_block_is_reused_without_page_faults():
    result = subprocess.run([sys.executable, "-c", _SECOND_BLOCK_FAULTS], capture_output=True,
                            text=True, check=True)
    answer = json.loads(result.stdout)
    assert answer["kept"] is True
    # 16 MiB is 4,096 pages: faulted in again when the block was handed back to the system.
    assert answer["faults"] < 100, answer


def test_set_once_per_process():
    assert keep_freed_memory() == keep_freed_memory()
    assert keep_freed_memory.cache_info().currsize == 1
