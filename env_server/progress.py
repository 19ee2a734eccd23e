"""The env server's progress line: what `docker-compose logs -f env-server` (and `logs/env_server.log` of a
`momarl launch` run) shows while a run goes.

One INFO line per iteration, but at most one every `every_s` seconds (fast iterations), always the first and the
last iteration: t/T, the iteration's J^m estimate (the mean over its actor episodes of the discounted return cut
at horizon H, under theta_t, the same number as the progress bar of `momarl train`/`launch`), seconds per
iteration since the previous line and the time left at that pace.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

PROGRESS_EVERY_S = 2.0


class ProgressLog:
    def __init__(self, log, iterations: int, horizon: int, clock: Callable[[], float],
                 every_s: float = PROGRESS_EVERY_S):
        self.log, self.iterations, self.horizon, self.clock, self.every_s = log, iterations, horizon, clock, every_s
        self._last_at: float | None = None  # clock of the last line
        self._last_t = 0

    def iteration(self, t: int, j_mean: Sequence[float]) -> bool:
        """After iteration t: log its line if one is due. Returns whether it logged."""
        now = self.clock()
        if self._last_at is not None and now - self._last_at < self.every_s and t != self.iterations:
            return False
        pace = ""
        if self._last_at is not None and t > self._last_t:
            per = (now - self._last_at) / (t - self._last_t)
            left = per * (self.iterations - t)
            pace = f"; {per:.2f} s/iteration" + (f", ~{_duration(left)} left" if t < self.iterations else "")
        self.log.info("iteration %d/%d: J estimate (horizon %d) %s%s", t, self.iterations, self.horizon,
                      " ".join(f"{j:.3f}" for j in j_mean), pace)
        self._last_at, self._last_t = now, t
        return True


def _duration(s: float) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"
