"""A stopwatch that adds up where the time goes, by name."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager


class Stopwatch:
    """``with clock("dynamics"): ...`` adds the block's wall time to ``clock.totals["dynamics"]``."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.totals[name] += time.perf_counter() - start

    def snapshot(self) -> dict[str, float]:
        return {k: round(v, 4) for k, v in self.totals.items()}
