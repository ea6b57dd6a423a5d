"""Baselines built from TorchRL parts: SAC (behaviour policies that make datasets, and the base of
RLPD)."""

from torchrl_modip.baselines.sac import (
    TRANSITION_KEYS,
    SACAgent,
    SACConfig,
    make_actor,
    make_loss,
    make_qvalue,
    make_replay_buffer,
)

__all__ = [
    "TRANSITION_KEYS",
    "SACAgent",
    "SACConfig",
    "make_actor",
    "make_loss",
    "make_qvalue",
    "make_replay_buffer",
]
