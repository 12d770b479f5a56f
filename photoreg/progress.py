"""Progress bars for long stages: on a terminal only, off with --quiet."""

from __future__ import annotations

import sys

from tqdm import tqdm


def progress_bar(total: int | None, desc: str, enabled: bool = True):
    return tqdm(total=total, desc=f"[photoreg] {desc}", leave=False, file=sys.stderr, dynamic_ncols=True,
                disable=not (enabled and sys.stderr.isatty()))
