"""A MODIP run's BC-pretrained diffusion policy, the starting point of DSRL and PA-RL.

Why from a MODIP run: the comparison gives every method that starts from BC the *same* BC, so
DSRL and PA-RL read the frozen BC actor and the encoder frozen with it (``MODIPAgent.freeze_bc``)
from the run's checkpoint, any checkpoint written after its BC stage (``checkpoints/last.pt``
of a run past BC pretraining, finished or not). The BC condition (``z_BC = h_BC(s)``, with
``s`` too under ``policy.condition=latent+observation``) is computed by that frozen encoder,
so the DP acts exactly as the run's BC read-out (``evaluate mode=bc``).
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from torchrl_modip.data import dataset_fingerprint
from torchrl_modip.modules import DiffusionChunkPolicy, PolicyCondition, get_chunk_policy
from torchrl_modip.training.outputs import CHECKPOINT


class PretrainedDP(nn.Module):
    """A diffusion chunk policy and the frozen map from observation to its condition.

    ``dp`` is a copy (DSRL keeps it frozen, PA-RL trains it); ``encoder`` is frozen; ``source``
    names where it came from (``init_from`` in the results, with :meth:`fingerprint`).
    """

    def __init__(
        self,
        dp: DiffusionChunkPolicy,
        encoder: nn.Module,
        condition: PolicyCondition,
        *,
        source: str = "none",
    ):
        super().__init__()
        self.dp, self.condition, self.source = dp, condition, source
        self.encoder = encoder.requires_grad_(False).eval()

    @property
    def noise_dim(self) -> int:
        """The size of one initial noise: the flattened chunk, ``H_π · A``."""
        return self.dp.chunk * self.dp.action_dim

    def cond(self, observation: Tensor) -> Tensor:
        """The DP's condition at ``observation [..., obs_dim]``."""
        return self.condition(self.encoder(observation), observation)

    def chunk_from_noise(self, observation: Tensor, noise: Tensor, steps: int | None = None):
        """The DDIM (eta=0) chunk ``[..., H_π, A]`` of ``noise [..., H_π·A]`` at ``observation``."""
        return self.dp.sample_chunks_from_noise(self.cond(observation), noise, steps)

    def check_fits(self, obs_dim: int, action_dim: int) -> None:
        """ValueError when the DP acts in another action space or reads other observations."""
        try:
            self.cond(torch.zeros(1, obs_dim))
        except RuntimeError as err:
            raise ValueError(
                f"init_from: {self.source} does not read {obs_dim}-dim observations ({err})"
            ) from err
        if self.dp.action_dim != action_dim:
            raise ValueError(
                f"init_from: {self.source} is a DP for {self.dp.action_dim}-dim actions, "
                f"the task has {action_dim}"
            )

    def train(self, mode: bool = True) -> PretrainedDP:
        """Like ``nn.Module.train``; the frozen encoder stays in eval mode."""
        super().train(mode)
        self.encoder.eval()
        return self

    def fingerprint(self) -> str:
        """A short hash (16 hex digits) of every weight and buffer of DP and encoder."""
        return dataset_fingerprint(TensorDict.from_module(self))

    def init_from(self) -> dict:
        """What a run's ``results.json`` records of its start: path and fingerprint."""
        return {"path": self.source, "fingerprint": self.fingerprint()}


def load_pretrained_dp(path: str | Path) -> PretrainedDP:
    """The frozen BC diffusion policy of a MODIP checkpoint (or of a run directory: its
    ``checkpoints/last.pt``); ValueError when it holds no BC diffusion policy."""
    from torchrl_modip.training.agent import load_agent  # the MODIP stack, only when needed

    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"init_from: {path} does not exist; point it at a MODIP run")
    agent, cfg = load_agent(path, ema=False)
    if cfg.policy.kind != "diffusion":
        raise ValueError(
            f"init_from: {path} is a run with a {cfg.policy.kind} policy; these baselines start "
            "from a diffusion policy (a MODIP run with policy.kind=diffusion)"
        )
    if agent.bc_actor is None:
        raise ValueError(
            f"init_from: {path} holds no BC policy yet (its run has not finished BC "
            "pretraining); point it at a run past its BC stage"
        )
    dp = copy.deepcopy(get_chunk_policy(agent.bc_actor)).requires_grad_(True)
    return PretrainedDP(dp, agent.bc_encoder, agent.condition, source=str(path))
