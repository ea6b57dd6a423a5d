"""Baselines built from TorchRL parts: SAC (behaviour policies that make datasets, and the base of
RLPD and DSRL), RLPD (``python -m torchrl_modip.baselines.rlpd``), DSRL
(``...baselines.dsrl``) and PA-RL (``...baselines.parl``), the last two started from a MODIP
run's BC diffusion policy (``baselines.pretrained``); all three run the loop of
``baselines.online``.

Left out of the paper's peers:

- DPPO (Ren et al., 2024) is on-policy PPO through the denoising chain: it needs many parallel
  envs and far more env steps than the comparison's off-policy budget (20k steps, one env).
- DQL (Wang et al., 2023) is an offline method (diffusion actor with a Q term, trained on the
  fixed dataset); the comparison is offline-to-online fine-tuning on one online budget.
"""

from torchrl_modip.baselines.sac import (
    SAC_LOSS_NAMES,
    TRANSITION_KEYS,
    SACAgent,
    SACConfig,
    make_actor,
    make_loss,
    make_qvalue,
    make_replay_buffer,
)

__all__ = [
    "SAC_LOSS_NAMES",
    "TRANSITION_KEYS",
    "SACAgent",
    "SACConfig",
    "make_actor",
    "make_loss",
    "make_qvalue",
    "make_replay_buffer",
]
