"""The training loop's clock: one cadence rule (:func:`due`) and one timer (:class:`Timer`)."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from torch import nn

__all__ = ["due", "Timer"]


def due(before: int, after: int, every: int) -> bool:
    """Whether a multiple of ``every`` lies in ``(before, after]``.

    A step counter that moved from ``before`` to ``after`` (by one update offline, by one
    collector batch online) has then crossed a log, evaluation or checkpoint point. Nothing is
    stored between calls, so a resumed run, or one resumed with another cadence, needs no
    "next point" counters.
    """
    return after // every > before // every


class Timer:
    """Wall seconds and counts per named section.

    ``totals`` (seconds only; the run's checkpointed stage times, ``results.json``'s
    ``stage_times_s``) grows for the whole run; :meth:`window` returns and clears what was
    timed since its last call, from which each log line reports rates.
    """

    def __init__(self, totals: dict[str, float]):
        self.totals = totals
        self._seconds: dict[str, float] = defaultdict(float)
        self._counts: dict[str, int] = defaultdict(int)

    @contextmanager
    def __call__(self, name: str, count: int = 1) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - start, count)

    def add(self, name: str, seconds: float, count: int = 1) -> None:
        self.totals[name] = self.totals.get(name, 0.0) + seconds
        self._seconds[name] += seconds
        self._counts[name] += count

    def time_calls(self, module: nn.Module, name: str) -> Callable[[], None]:
        """Times every forward call of ``module`` under ``name``; returns the remover."""
        start = [0.0]

        def pre(*args) -> None:
            start[0] = time.perf_counter()

        def post(*args) -> None:
            self.add(name, time.perf_counter() - start[0])

        handles = [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
        return lambda: [handle.remove() for handle in handles]

    def rates(self) -> dict[str, float]:
        """The online loop's rates over :meth:`window` (which this clears): env steps and
        updates per second, and the planner's milliseconds per env step (several envs share
        a call)."""
        window, metrics = self.window(), {}
        for key, name in (("env_steps_per_s", "collection_s"), ("updates_per_s", "finetune_s")):
            seconds, count = window.get(name, (0.0, 0))
            if count:
                metrics[f"time/{key}"] = count / max(seconds, 1e-9)
        planning_s, _ = window.get("planning_s", (0.0, 0))
        steps = window.get("collection_s", (0.0, 0))[1]
        if planning_s and steps:
            metrics["time/planning_ms_per_step"] = 1e3 * planning_s / steps
        return metrics

    def window(self) -> dict[str, tuple[float, int]]:
        """``{name: (seconds, count)}`` since the previous call."""
        out = {name: (self._seconds[name], self._counts[name]) for name in self._seconds}
        self._seconds.clear()
        self._counts.clear()
        return out
