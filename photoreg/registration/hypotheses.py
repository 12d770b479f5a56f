"""A Sim(3) hypothesis: what every coarse generator returns and the verifier (verify.py) ranks."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..geometry.sim3 import Sim3


@dataclass
class Hypothesis:
    transform: Sim3  # maps B's coordinates into A's frame
    source: str  # the generator, e.g. "keypoints", "features3d", "axes", "points"
    score: float  # the generator's own score, higher is better
    info: dict = field(default_factory=dict)  # JSON-serialisable diagnostics
