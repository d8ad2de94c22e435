"""Run one CLI command against several output targets in this (sub)process; used by
test_output_targets.py.

``python output_targets.py CASES.json RESULTS.json``: CASES is a list of {"argv": [...],
"fifo": path or null, "size_limit_bytes": int or null}. For each case the command runs through
``stabledrive.cli.main`` with stderr captured; a FIFO target gets a reader thread first, and a
size limit is set with ``RLIMIT_FSIZE`` around the call only (what ``ulimit -f`` sets). RESULTS
gets one {"status", "stderr", "fifo_bytes"} per case.
"""

from __future__ import annotations

import contextlib
import io
import json
import resource
import sys
import threading
from pathlib import Path
from typing import Any

from stabledrive.cli import main


def _run(case: dict[str, Any]) -> dict[str, Any]:
    received: list[bytes] = []
    reader = None
    if case.get("fifo"):
        reader = threading.Thread(target=lambda: received.append(Path(case["fifo"]).read_bytes()))
        reader.start()
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    stderr = io.StringIO()
    try:
        if case.get("size_limit_bytes") is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (case["size_limit_bytes"], hard))
        with contextlib.redirect_stderr(stderr):
            status = main(case["argv"])
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    if reader is not None:
        reader.join(timeout=30)
    return {"status": status, "stderr": stderr.getvalue(),
            "fifo_bytes": len(received[0]) if received else None}


if __name__ == "__main__":
    cases = json.loads(Path(sys.argv[1]).read_text())
    results = [_run(case) for case in cases]
    Path(sys.argv[2]).write_text(json.dumps(results))
