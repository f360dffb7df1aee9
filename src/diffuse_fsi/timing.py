"""Per-phase wall-clock accounting (assembly / solve / other, per sub-problem).

Timings are *reported* (``bench/``), never asserted on.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Iterator


class PhaseTimer:
    """Accumulates wall time per ``(group, phase)`` key, e.g. ``("navier_stokes", "solve")``."""

    def __init__(self) -> None:
        self.seconds: dict[tuple[str, str], float] = defaultdict(float)
        self.calls: dict[tuple[str, str], int] = defaultdict(int)

    @contextmanager
    def __call__(self, group: str, phase: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[(group, phase)] += time.perf_counter() - t0
            self.calls[(group, phase)] += 1

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()

    def as_dict(self) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        for (group, phase), s in sorted(self.seconds.items()):
            out.setdefault(group, {})[phase] = s
        return out

    def total(self, phase: str | None = None) -> float:
        return sum(s for (g, p), s in self.seconds.items() if phase is None or p == phase)
