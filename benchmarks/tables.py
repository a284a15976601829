"""The markdown tables the offline benchmarks print, and write with --out."""

from __future__ import annotations

import sys
from pathlib import Path


def emit(lines: list[str], out: Path | None) -> int:
    """Print the table's lines and, given ``out``, write them there too; the exit code 0."""
    text = "\n".join(lines) + "\n"
    sys.stdout.write(text)
    if out:
        out.write_text(text)
    return 0
