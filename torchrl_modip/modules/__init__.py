"""MODIP's learned components: world model, critic, chunk policies (diffusion, Gaussian)."""

from torchrl_modip.modules.actor import (
    POLICY_COND_KEY,
    ChunkPolicyDistribution,
    PolicyCondition,
    get_chunk_policy,
    make_chunk_actor,
    make_diffusion_actor,
    make_gaussian_actor,
    make_policy_condition,
)
from torchrl_modip.modules.critic import Critic
from torchrl_modip.modules.diffusion import DiffusionChunkPolicy, squaredcos_cap_v2_betas
from torchrl_modip.modules.gaussian import GaussianChunkPolicy
from torchrl_modip.modules.world_model import LatentWorldModel

__all__ = [
    "POLICY_COND_KEY",
    "ChunkPolicyDistribution",
    "Critic",
    "DiffusionChunkPolicy",
    "GaussianChunkPolicy",
    "LatentWorldModel",
    "PolicyCondition",
    "get_chunk_policy",
    "make_chunk_actor",
    "make_diffusion_actor",
    "make_gaussian_actor",
    "make_policy_condition",
    "squaredcos_cap_v2_betas",
]
