"""Benchmark reports with hand-written notes: the generated part is rewritten, the notes below a marker kept."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from photoreg.io.safe import atomic_write_text  # noqa: E402


def write_keeping_notes(path: Path, generated: str, mark: str) -> None:
    """Write `generated` to path atomically, followed by the notes of the file already there (everything
    below the line `mark`, the mark included) if it has them."""
    path = Path(path)
    old = path.read_text() if path.is_file() else ""
    atomic_write_text(path, generated + "\n" + mark + old.split(mark, 1)[1] if mark in old else generated)
