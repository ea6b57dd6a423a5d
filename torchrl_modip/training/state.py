"""The counters of one training run, as its checkpoint's ``"state"`` entry holds them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass
class TrainState:
    """Counters a checkpoint restores (besides networks, optimizers, buffer and RNG)."""

    stage: str = "model"
    stage_step: int = 0  # updates done in the current offline stage
    env_steps: int = 0  # online env steps collected
    updates: int = 0  # online updates done: t of beta(t) and lambda(t)
    update_credit: float = 0.0  # fractional updates carried to the next batch
    skipped_updates: int = 0  # updates skipped for a non-finite loss or gradient, all stages
    env_errors: int = 0  # collection env steps that raised (env rebuilt, episode truncated)
    bc_eval: dict | None = None
    history: list = field(default_factory=list)  # one dict per evaluation
    timings: dict = field(default_factory=dict)  # wall seconds per stage

    @classmethod
    def from_checkpoint(cls, saved: dict) -> TrainState:
        """The counters of a checkpoint's ``"state"``; entries of older layouts (the "next ..."
        counters, now the buffer's) are dropped."""
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in saved.items() if k in known})

    def where(self) -> str:
        """The run's position, as a stop message names it."""
        step = (
            f"env step {self.env_steps}" if self.stage == "online" else f"update {self.stage_step}"
        )
        return f"stage {self.stage}, {step}"
