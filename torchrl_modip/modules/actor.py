"""TorchRL ``ProbabilisticActor`` faces for chunk policies (diffusion and tanh-Gaussian).

A chunk policy is an ``nn.Module`` with ``sample_chunks(cond, n, *, generator=None)``,
``deterministic_chunks(cond)``, ``bc_loss(cond, chunk)`` and attributes ``cond_dim``,
``action_dim``, ``chunk``. :func:`make_chunk_actor` wraps one so that it writes ``"action"``
(the chunk's first action) and ``"action_chunk"`` ``[H_π, A]``. :class:`PolicyCondition` builds
the condition it reads from the latent (and, optionally, the observation).
"""

from __future__ import annotations

import functools
import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torch import distributions as D
from torchrl.data import Bounded, Composite
from torchrl.modules import ProbabilisticActor

from torchrl_modip.keys import require_key
from torchrl_modip.modules.diffusion import DiffusionChunkPolicy
from torchrl_modip.modules.gaussian import GaussianChunkPolicy

__all__ = [
    "POLICY_COND_KEY",
    "ChunkPolicyDistribution",
    "PolicyCondition",
    "make_chunk_actor",
    "make_diffusion_actor",
    "make_gaussian_actor",
    "get_chunk_policy",
    "make_policy_condition",
]

POLICY_COND_KEY = "policy_cond"  # what MODIP's actors read: PolicyCondition's output


class PolicyCondition(nn.Module):
    """The chunk policy's condition from the latent ``z = h(s)`` and the observation ``s``.

    ``"latent"``: ``z``, the paper's ``ε_φ(a^k, k, h(s))`` (Eq. (4)).
    ``"latent+observation"``: ``[z, s]``, a departure from the paper. On hopper-medium data a
    DP cloned on the world model's latent alone never learned to hop (its score fell as BC
    training went on), while one cloned on ``[z, s]`` matched the data (docs/design.md, "What
    the policy is conditioned on"). The latent is trained for the model's losses, not to keep
    what imitation needs.
    The observation exists only at real states: with it, the policy cannot be sampled at
    imagined latents (``observation=None`` raises).
    """

    MODES = ("latent", "latent+observation")

    def __init__(self, mode: str = "latent"):
        super().__init__()
        if mode not in self.MODES:
            raise ValueError(f"condition must be one of {self.MODES}, got {mode!r}")
        self.mode = mode

    @property
    def reads_observation(self) -> bool:
        return self.mode == "latent+observation"

    def dim(self, latent_dim: int, obs_dim: int) -> int:
        return latent_dim + obs_dim * self.reads_observation

    def forward(self, latent: Tensor, observation: Tensor | None = None) -> Tensor:
        if not self.reads_observation:
            return latent
        if observation is None:
            raise ValueError(
                "a latent+observation policy condition needs the observation; it cannot be "
                "sampled at imagined latents (use policy.condition=latent for that)"
            )
        return torch.cat([latent, observation.to(latent.dtype)], dim=-1)

    def extra_repr(self) -> str:
        return repr(self.mode)


def make_policy_condition(
    mode: str = "latent", *, latent_key: NestedKey = "latent"
) -> TensorDictModule:
    """``latent_key`` (and ``"observation"``) ``-> "policy_cond"``: put before an actor built
    with ``in_key=POLICY_COND_KEY``."""
    condition = PolicyCondition(mode)
    in_keys = [latent_key, "observation"] if condition.reads_observation else [latent_key]
    return TensorDictModule(condition, in_keys=in_keys, out_keys=[POLICY_COND_KEY])


class ChunkPolicyDistribution(D.Distribution):
    """A distribution whose samples are ``(first action, chunk)`` drawn by a chunk policy.

    ``sample()`` runs the policy's sampler (the reverse diffusion chain for the DP);
    ``deterministic_sample`` (also used for ``mode`` and ``mean``, which have no closed form for
    a diffusion model) is the policy's ``deterministic_chunks``: ``tanh(μ)`` for the Gaussian
    policy, a sample for the DP (it has no mode). There is no tractable
    likelihood for a diffusion policy, so ``log_prob`` raises.
    """

    arg_constraints: dict = {}
    has_rsample = False

    def __init__(self, cond: Tensor, policy: nn.Module):
        self.cond, self.policy = cond, policy
        super().__init__(
            batch_shape=cond.shape[:-1],
            event_shape=torch.Size([policy.chunk, policy.action_dim]),
            validate_args=False,
        )

    def _split(self, chunks: Tensor) -> tuple[Tensor, Tensor]:
        return chunks[..., 0, :], chunks

    def sample(self, sample_shape: torch.Size | tuple = ()) -> tuple[Tensor, Tensor]:
        sample_shape = torch.Size(sample_shape)
        chunks = self.policy.sample_chunks(self.cond, math.prod(sample_shape))  # [..., n, H, A]
        chunks = chunks.movedim(-3, 0).reshape(
            *sample_shape, *chunks.shape[:-3], *chunks.shape[-2:]
        )
        return self._split(chunks)

    @functools.cached_property
    def deterministic_sample(self) -> tuple[Tensor, Tensor]:
        # cached: tensordict reads it twice (``hasattr``, then the value), and for the DP each
        # read is a fresh sample, a second reverse chain and a second draw from the RNG
        return self._split(self.policy.deterministic_chunks(self.cond))

    @property
    def mode(self) -> tuple[Tensor, Tensor]:
        return self.deterministic_sample

    @property
    def mean(self) -> tuple[Tensor, Tensor]:
        return self.deterministic_sample

    def log_prob(self, value: Tensor) -> Tensor:
        raise NotImplementedError(
            f"{type(self.policy).__name__} actors have no tractable log-probability; train them "
            "with the policy's bc_loss (DiffusionBCLoss) and build the actor with "
            "return_log_prob=False."
        )


class _ConditionPassthrough(nn.Module):
    """Hands the condition to the distribution unchanged and owns the chunk policy.

    Owning it registers the policy's parameters in ``actor.parameters()`` / ``state_dict``.
    """

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, cond: Tensor) -> Tensor:
        return cond


class _ConditionReader(TensorDictModule):
    """The actor's first module: a missing condition key raises a ``KeyError`` that names it.

    Without the key, TensorDict hands ``None`` on and the actor fails later with an unrelated
    message; an actor reading ``"observation"`` fed latents (``"latent"``) is the usual cause.
    """

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        require_key(
            tensordict,
            self.in_keys[0],
            "The actor reads its condition",
            "Build it with in_key=<key> (make_diffusion_actor, make_gaussian_actor, "
            "make_chunk_actor).",
        )
        return super().forward(tensordict, *args, **kwargs)


def make_chunk_actor(
    policy: nn.Module,
    *,
    in_key: str = "observation",
    spec: Composite | None = None,
) -> ProbabilisticActor:
    """Wrap a chunk policy as a ``ProbabilisticActor`` reading ``in_key`` (an input without it
    raises a ``KeyError`` naming it and the keys present).

    Writes ``"action"`` ``[A]`` and ``"action_chunk"`` ``[H_π, A]``. The default interaction type
    is RANDOM (a fresh sample per call); under
    ``set_interaction_type(InteractionType.DETERMINISTIC)`` (or MODE/MEAN) it writes the policy's
    ``deterministic_chunks`` (``tanh(μ)`` for the Gaussian policy, a sample from torch's global
    RNG for the DP, repeatable under ``torch.manual_seed``). ``spec`` defaults to ``[-1, 1]``
    bounds on both keys.
    """
    if spec is None:
        spec = Composite(
            action=Bounded(-1.0, 1.0, shape=(policy.action_dim,)),
            action_chunk=Bounded(-1.0, 1.0, shape=(policy.chunk, policy.action_dim)),
        )
    params = _ConditionReader(_ConditionPassthrough(policy), in_keys=[in_key], out_keys=[in_key])
    return ProbabilisticActor(
        params,
        in_keys={"cond": in_key},
        out_keys=["action", "action_chunk"],
        spec=spec,
        distribution_class=ChunkPolicyDistribution,
        distribution_kwargs={"policy": policy},
        default_interaction_type=InteractionType.RANDOM,
        return_log_prob=False,
    )


def make_diffusion_actor(
    cond_dim: int,
    action_dim: int,
    *,
    in_key: str = "observation",
    spec: Composite | None = None,
    **policy_kwargs,
) -> ProbabilisticActor:
    """A ``ProbabilisticActor`` over a new :class:`DiffusionChunkPolicy` (``policy_kwargs``:
    its ``chunk``, ``denoising_steps``, ``hidden``, ``blocks``, ``dropout``, ``emb_dim``,
    with its defaults).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_modip.modules import make_diffusion_actor
        >>> actor = make_diffusion_actor(11, 3, chunk=4, denoising_steps=5, hidden=64)
        >>> td = actor(TensorDict(observation=torch.randn(2, 11), batch_size=[2]))
        >>> td["action"].shape, td["action_chunk"].shape  # the chunk's first action is executed
        (torch.Size([2, 3]), torch.Size([2, 4, 3]))
        >>> bool(td["action_chunk"].abs().max() <= 1)
        True
    """
    policy = DiffusionChunkPolicy(cond_dim, action_dim, **policy_kwargs)
    return make_chunk_actor(policy, in_key=in_key, spec=spec)


def make_gaussian_actor(
    cond_dim: int,
    action_dim: int,
    *,
    in_key: str = "observation",
    spec: Composite | None = None,
    **policy_kwargs,
) -> ProbabilisticActor:
    """A ``ProbabilisticActor`` over a new :class:`GaussianChunkPolicy` (``policy_kwargs``:
    its ``chunk``, ``mlp_dim``, ``log_std_min``, ``log_std_max``, ``nll_beta``, with its
    defaults)."""
    policy = GaussianChunkPolicy(cond_dim, action_dim, **policy_kwargs)
    return make_chunk_actor(policy, in_key=in_key, spec=spec)


def get_chunk_policy(obj: nn.Module) -> nn.Module:
    """The chunk policy inside an actor built here, or ``obj`` itself if it is one."""
    for module in obj.modules():
        if hasattr(module, "sample_chunks"):
            return module
    raise TypeError(f"{type(obj).__name__} contains no chunk policy (nothing has sample_chunks)")
