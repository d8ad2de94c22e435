"""Progress bars that stay out of logs: shown only when asked for and stderr is a terminal.

Every long command has ``--no-progress``; without a terminal (a log file, a pipe, a batch job)
bars are off anyway, so logs get no carriage-return spam.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO


def progress_enabled(requested: bool = True, stream: TextIO | None = None) -> bool:
    """True iff bars were requested and ``stream`` (default stderr, where tqdm draws) is a TTY."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    return bool(requested and isatty is not None and isatty())


def progress_bar(requested: bool = True, **tqdm_kwargs: Any) -> Any:
    """A tqdm bar (``tqdm_kwargs`` as for ``tqdm``), disabled unless :func:`progress_enabled`.

    A disabled bar still accepts ``update``/``set_postfix``/``close`` and iterates, so callers
    need no branches.
    """
    from tqdm import tqdm

    return tqdm(disable=not progress_enabled(requested), **tqdm_kwargs)
