"""The trainer's two stop rules, kept out of its loop: SIGTERM/SIGINT stop a run at a step
boundary with a checkpoint, and ``optim.max_nonfinite`` skipped updates in a row stop it
without one, so the last checkpoint stays from before the divergence."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from torchrl_modip.runtime import RunStopped, StopSignals
from torchrl_modip.training.outputs import checkpoint_note


class RunGuard:
    """``with guard:`` catches SIGTERM/SIGINT (:class:`~torchrl_modip.runtime.StopSignals`);
    :meth:`stop_if_signalled` and :meth:`count_skipped` are called at the loops' boundaries.

    Args:
        checkpoint: the run's ``last.pt``, named by the stop messages.
        max_nonfinite: ``optim.max_nonfinite``.
    """

    def __init__(self, checkpoint: Path, max_nonfinite: int):
        self.checkpoint, self.max_nonfinite = checkpoint, max_nonfinite
        self._signals = StopSignals()
        self._nonfinite_streak = 0  # consecutive skipped updates (not checkpointed)

    def __enter__(self) -> RunGuard:
        self._signals.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._signals.__exit__(*exc)

    def stop_if_signalled(self, where: str, save: Callable[[], object] | None) -> None:
        """After SIGTERM/SIGINT: ``save()`` (``None``: just saved) and raise :class:`RunStopped`."""
        self._signals.check(where, self.checkpoint, save)

    def count_skipped(self, metrics: dict, state) -> None:
        """Count in ``state.skipped_updates`` an update whose model or policy step was skipped
        as non-finite; raise :class:`RunStopped` at ``max_nonfinite`` of them in a row."""
        if not (metrics.get("skipped_model", 0) or metrics.get("skipped_policy", 0)):
            self._nonfinite_streak = 0
            return
        state.skipped_updates += 1
        self._nonfinite_streak += 1
        limit = self.max_nonfinite
        if self._nonfinite_streak >= limit:
            raise RunStopped(
                f"error: {limit} consecutive updates had a non-finite loss or gradient "
                f"(optim.max_nonfinite={limit}), all skipped; stopped without saving: "
                + checkpoint_note(self.checkpoint, "is from before the divergence"),
                1,
            )
