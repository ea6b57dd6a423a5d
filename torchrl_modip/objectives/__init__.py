"""MODIP's losses: world model + critic (Eq. (3)) and chunk-policy distillation (Eq. (5)); the
``tdmpc2`` ablation's policy objective (TD-MPC2's)."""

from torchrl_modip.objectives.diffusion_bc import DiffusionBCLoss
from torchrl_modip.objectives.modip import MODIPLoss, value_advantage_loss
from torchrl_modip.objectives.tdmpc2_policy import RunningScale, TDMPC2PolicyLoss

__all__ = [
    "DiffusionBCLoss",
    "MODIPLoss",
    "RunningScale",
    "TDMPC2PolicyLoss",
    "value_advantage_loss",
]
