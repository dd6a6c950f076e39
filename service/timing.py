"""Stage timings in milliseconds, as reported in every answer's `timing_ms`."""

import time


class Stopwatch:
    """Laps named after pipeline stages; a repeated name accumulates (e.g. RANSAC over top_k)."""

    def __init__(self):
        self.ms: dict[str, float] = {}
        self._start = self._last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = round(self.ms.get(name, 0.0) + 1000 * (now - self._last), 3)
        self._last = now

    def add(self, laps: dict[str, float]) -> None:
        """Merge laps measured elsewhere (the engine's), then restart the current lap."""
        for name, ms in laps.items():
            self.ms[name] = round(self.ms.get(name, 0.0) + ms, 3)
        self._last = time.perf_counter()

    def done(self) -> dict[str, float]:
        self.ms["total"] = round(1000 * (time.perf_counter() - self._start), 3)
        return self.ms
