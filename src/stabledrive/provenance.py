"""Where a result came from: the package version and, in a git checkout, its commit.

Reports record both (``metrics.json``) so a number can be traced to the code that produced it.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

from stabledrive import __version__

_PACKAGE_DIR = Path(__file__).resolve().parent


def _git(*args: str) -> str | None:
    try:
        run = subprocess.run(["git", *args], cwd=_PACKAGE_DIR, capture_output=True, text=True,
                             timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None  # no git executable, or it hung
    return run.stdout.strip() if run.returncode == 0 else None


def git_commit() -> str | None:
    """The commit of the checkout the package is imported from; None outside a checkout."""
    return _git("rev-parse", "--verify", "HEAD") or None


def provenance() -> dict[str, Any]:
    """``stabledrive_version``, ``git_commit`` (None outside a checkout) and ``git_dirty``
    (tracked files changed since that commit; None without a commit)."""
    commit = git_commit()
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"stabledrive_version": __version__, "git_commit": commit,
            "git_dirty": None if status is None else bool(status)}
