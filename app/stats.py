"""Rolling timings of the live path's stages and of the interface's frames."""
from __future__ import annotations

import time
from collections import deque

#: Stages in the order the stats panel lists them: the prediction (worker thread), the upload
#: to polyscope and the callback's own work (main thread).
STAGES = ("mlp", "solve", "place", "overlay", "upload", "callback")


class Stats:
    """Means over the last ``window`` samples of named stages, and event rates.

    Parameters
    ----------
    window : int
        Samples kept per stage.
    """

    def __init__(self, window: int = 30):
        self.window = window
        self._seconds: dict[str, deque] = {}
        self._events: dict[str, deque] = {}

    def record(self, stage: str, seconds: float) -> None:
        """Add one duration of ``stage``."""
        self._seconds.setdefault(stage, deque(maxlen=self.window)).append(seconds)

    def mean(self, stage: str) -> float | None:
        """Mean seconds of ``stage`` over the window (``None`` before the first sample)."""
        samples = self._seconds.get(stage)
        return sum(samples) / len(samples) if samples else None

    def peak(self, stage: str) -> float | None:
        """Largest duration of ``stage`` in the window."""
        samples = self._seconds.get(stage)
        return max(samples) if samples else None

    def tick(self, event: str, now: float | None = None) -> None:
        """Count one occurrence of ``event`` (a frame, a displayed prediction)."""
        times = self._events.setdefault(event, deque(maxlen=self.window + 1))
        times.append(time.perf_counter() if now is None else now)

    def rate(self, event: str) -> float | None:
        """Occurrences per second of ``event`` over the window."""
        times = self._events.get(event)
        if not times or len(times) < 2 or times[-1] <= times[0]:
            return None
        return (len(times) - 1) / (times[-1] - times[0])

    def lines(self) -> list[str]:
        """The stats panel: one line per stage with samples, then the rates."""
        out = [f"{stage:<9} {1000 * self.mean(stage):7.1f} ms  (peak {1000 * self.peak(stage):.1f})"
               for stage in STAGES if self.mean(stage) is not None]
        for event, label in (("frame", "frames"), ("prediction", "predictions shown")):
            hz = self.rate(event)
            if hz is not None:
                out.append(f"{label:<18} {hz:6.1f} Hz")
        return out
