"""Check that every relative link and ``#anchor`` in README.md and docs/*.md resolves.

Usage: ``python scripts/check_links.py [REPOSITORY_ROOT]`` (default: the current folder).

A link ``[text](target)`` whose target has no scheme (``http:``, ``https:``, ``mailto:`` are
skipped) must name a file inside the repository; its ``#anchor``, if any, must be a heading of
that Markdown file (or of the linking file, for a bare ``#anchor``). Anchors follow GitHub's
heading slugs: link markup reduced to its text, backticks dropped, lower case, every character
other than a word character, ``-`` or a space dropped, spaces to ``-``, the n-th repeat of a
slug suffixed ``-n``. Lines inside code fences (```` ``` ````) are neither links nor headings.

Prints one line per broken link (``FILE:LINE: TARGET: reason``) and a count; exits 1 when any
link is broken, else 0.
"""
from __future__ import annotations

import re
import sys
from collections.abc import Iterator
from pathlib import Path

#: ``[text](target)`` or ``![alt](target "title")``; the text may hold one level of brackets.
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
#: A Markdown ATX heading: its level marks and its text (closing marks dropped).
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
#: A target with a URL scheme, which this check does not follow.
SCHEME = re.compile(r"^[a-z]+:")


def prose_lines(path: Path) -> Iterator[tuple[int, str]]:
    """The (1-based line number, line) pairs of ``path`` outside code fences."""
    in_fence = False
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
            continue
        if not in_fence:
            yield number, line


def slug(heading: str) -> str:
    """GitHub's anchor for the text of one heading (without the repeat suffix)."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps only its text
    text = text.replace("`", "").strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor the headings of the Markdown file ``path`` define."""
    repeats: dict[str, int] = {}
    found: set[str] = set()
    for _, line in prose_lines(path):
        match = HEADING.match(line)
        if match:
            base = slug(match.group(2))
            count = repeats.get(base, 0)
            found.add(base if count == 0 else f"{base}-{count}")
            repeats[base] = count + 1
    return found


def broken_links(root: Path, files: list[Path]) -> tuple[int, list[str]]:
    """The number of relative links checked in ``files`` and one message per broken one."""
    errors: list[str] = []
    checked = 0
    anchor_cache: dict[Path, set[str]] = {}
    for path in files:
        for number, line in prose_lines(path):
            for target in LINK.findall(line):
                if SCHEME.match(target):
                    continue
                checked += 1
                file_part, _, anchor = target.partition("#")
                destination = (path.parent / file_part).resolve() if file_part else path
                where = f"{path.relative_to(root)}:{number}: {target}"
                if not destination.is_relative_to(root):
                    errors.append(f"{where}: outside the repository")
                elif not destination.exists():
                    errors.append(f"{where}: no such file")
                elif anchor:
                    if destination.suffix != ".md":
                        errors.append(f"{where}: an anchor into a file that is not Markdown")
                        continue
                    if destination not in anchor_cache:
                        anchor_cache[destination] = anchors(destination)
                    if anchor not in anchor_cache[destination]:
                        errors.append(f"{where}: no heading #{anchor}")
    return checked, errors


def main(argv: list[str]) -> int:
    """Check README.md and docs/*.md under the root named in ``argv`` (default ``.``)."""
    root = Path(argv[1] if len(argv) > 1 else ".").resolve()
    files = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    checked, errors = broken_links(root, files)
    for error in errors:
        print(error)
    print(f"{checked} relative links in {len(files)} files; {len(errors)} broken")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
