"""Progress bars for long stages: on a terminal only, off with --quiet."""

from __future__ import annotations

import sys

from tqdm import tqdm


def progress_bar(total: int | None, desc: str, enabled: bool = True):
    return tqdm(total=total, desc=f"[photoreg] {desc}", leave=False, file=sys.stderr, dynamic_ncols=True,
                disable=not (enabled and sys.stderr.isatty()))


class StepBar:
    """A bar over a command's named steps (read, check, transform, write): on a 5M-Gaussian model
    each takes seconds, so the user sees which one is running."""

    def __init__(self, steps, enabled: bool = True):
        self._steps = list(steps)
        self._i = 0
        self._bar = progress_bar(len(self._steps), self._steps[0], enabled)

    def advance(self) -> None:
        self._bar.update(1)
        self._i += 1
        if self._i < len(self._steps):
            self._bar.set_description_str(f"[photoreg] {self._steps[self._i]}")

    def __enter__(self) -> "StepBar":
        return self

    def __exit__(self, *exc) -> bool:
        self._bar.close()
        return False
