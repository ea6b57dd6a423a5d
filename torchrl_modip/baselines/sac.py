"""Soft Actor-Critic from TorchRL parts: the behaviour-policy trainer and the base of RLPD.

Why each part is what it is:

- The actor is a ``ProbabilisticActor`` with a ``TanhNormal`` over an MLP and a
  ``NormalParamExtractor``, so a TorchRL ``Collector`` samples from it (exploration) and
  ``ExplorationType.DETERMINISTIC`` gives ``tanh(loc)`` (evaluation, dataset recording).
  Actions are in [-1, 1], the library's convention. The scale is ``biased_softplus_1.0`` with a
  floor of 0.1, as in TorchRL's ``sota-implementations/sac``.
- The critics are ``ValueOperator``s on ``(observation, action)``. ``layer_norm`` (critics
  only), ``critic_hidden`` and ``num_qvalue_nets`` are there for RLPD (LayerNorm critics, deeper
  on sparse tasks, an ensemble); plain SAC uses ``False``, ``hidden`` and 2.
- ``SACLoss`` (SAC v2: no separate V network, min over the Q nets in the target, automatic
  entropy with target ``-action_dim``, MSE critic loss as in the SAC paper) with target Q nets
  moved by ``SoftUpdate``. Terminations stop the bootstrap, truncations do not (TED keys).
- Defaults are the SAC paper's (Haarnoja et al., 2018, Table 1): 256x256 ReLU MLPs, Adam at
  3e-4 for actor, critics and temperature, batch 256, gamma 0.99, tau 0.005.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

# What a replay buffer keeps of a collected step: the TED transition, nothing of the collector.
TRANSITION_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
)
# What SACAgent.update returns (and the log columns of the learners built on it).
SAC_LOSS_NAMES = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")


@dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (defaults: the SAC paper's, see the module docstring)."""

    hidden: tuple[int, ...] = (256, 256)
    layer_norm: bool = False  # the critics' (RLPD's LayerNorm critics); the actor has none
    critic_hidden: tuple[int, ...] | None = None  # None: ``hidden``
    num_qvalue_nets: int = 2
    lr: float = 3e-4
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    alpha_init: float = 1.0

    @classmethod
    def from_dict(cls, values: dict):
        """The config of ``asdict(config)`` (a checkpoint's): lists back to tuples."""
        tuples = {k: tuple(v) for k, v in values.items() if k.endswith("hidden") and v}
        return cls(**{**values, **tuples})


def _mlp(in_features: int, out_features: int, hidden: tuple[int, ...], layer_norm: bool) -> MLP:
    norm = {"norm_class": nn.LayerNorm, "norm_kwargs": [{"normalized_shape": h} for h in hidden]}
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=list(hidden),
        activation_class=nn.ReLU,
        **(norm if layer_norm else {}),
    )


def action_spec(action_dim: int) -> Bounded:
    """The library's action box: [-1, 1] in every dimension."""
    return Bounded(-1.0, 1.0, shape=(action_dim,))


def make_actor(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: tuple[int, ...] = (256, 256),
    layer_norm: bool = False,
) -> ProbabilisticActor:
    """Tanh-Gaussian policy: ``"observation"`` -> ``"loc"``, ``"scale"`` -> ``"action"``."""
    net = nn.Sequential(
        _mlp(obs_dim, 2 * action_dim, hidden, layer_norm),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=0.1),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec(action_dim),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0, "tanh_loc": False},
    )


def make_qvalue(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: tuple[int, ...] = (256, 256),
    layer_norm: bool = False,
) -> ValueOperator:
    """Q(observation, action) -> ``"state_action_value"``."""
    return ValueOperator(
        _mlp(obs_dim + action_dim, 1, hidden, layer_norm), in_keys=["observation", "action"]
    )


def make_loss(
    actor: ProbabilisticActor,
    qvalue: ValueOperator,
    action_dim: int,
    *,
    num_qvalue_nets: int = 2,
    gamma: float = 0.99,
    alpha_init: float = 1.0,
) -> SACLoss:
    """``SACLoss`` with ``num_qvalue_nets`` critics (copies of ``qvalue``, each initialised
    afresh by the loss) and their delayed targets, TD(0) at ``gamma``."""
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=num_qvalue_nets,
        loss_function="l2",
        alpha_init=alpha_init,
        action_spec=action_spec(action_dim),
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=gamma)
    return loss


def make_replay_buffer(capacity: int, batch_size: int | None) -> TensorDictReplayBuffer:
    """Uniform replay over ``capacity`` transitions kept in memory (``LazyTensorStorage``)."""
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity),
        sampler=RandomSampler(),
        batch_size=batch_size,
    )


class SACAgent:
    """Networks, ``SACLoss``, ``SoftUpdate`` and the three Adam optimizers of one SAC learner.

    ``actor`` is the acting policy (a ``Collector`` can take it as is: the loss trains these
    same parameters). ``update(batch)`` is one gradient step on each of actor, critics and
    temperature followed by the target update; it takes any TED batch, so an RLPD learner can
    feed it mixed offline/online samples. Subclasses (RLPD) change the loss
    (:meth:`build_loss`), the config class and the update; ``sparse`` is kept for them.
    """

    config_class: type = SACConfig
    fused_adam = False

    def __init__(
        self, obs_dim: int, action_dim: int, config: SACConfig | None = None, *, sparse=False
    ):
        config = self.config_class() if config is None else config
        self.obs_dim, self.action_dim, self.config = obs_dim, action_dim, config
        self.sparse = sparse
        self.actor = make_actor(obs_dim, action_dim, hidden=tuple(config.hidden))
        qvalue = make_qvalue(
            obs_dim, action_dim, hidden=self.critic_hidden, layer_norm=config.layer_norm
        )
        self.loss = self.build_loss(self.actor, qvalue)
        self.target_update = SoftUpdate(self.loss, tau=config.tau)
        params = {
            "actor": self.loss.actor_network_params.values(True, True),
            "qvalue": self.loss.qvalue_network_params.values(True, True),
            "alpha": [self.loss.log_alpha],
        }
        self.optimizers = {
            k: torch.optim.Adam(list(v), lr=config.lr, fused=self.fused_adam or None)
            for k, v in params.items()
        }

    @property
    def critic_hidden(self) -> tuple[int, ...]:
        """The critics' hidden layers: ``config.critic_hidden``, else ``config.hidden``."""
        return tuple(self.config.critic_hidden or self.config.hidden)

    def build_loss(self, actor: ProbabilisticActor, qvalue: ValueOperator) -> SACLoss:
        """SAC's loss (:func:`make_loss`) with the config's ensemble size, gamma and alpha."""
        cfg = self.config
        return make_loss(
            actor,
            qvalue,
            self.action_dim,
            num_qvalue_nets=cfg.num_qvalue_nets,
            gamma=cfg.gamma,
            alpha_init=cfg.alpha_init,
        )

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One SAC step on ``batch``; returns the detached loss terms, ``alpha`` and ``entropy``.

        The three losses can be summed: ``SACLoss`` detaches the critics in the actor loss and
        the log-probabilities in the temperature loss, so each optimizer sees its own gradient.
        """
        out = self.loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        for optimizer in self.optimizers.values():
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        self.target_update.step()
        return out.select(*SAC_LOSS_NAMES).detach()

    def state_dict(self, *, optimizers: bool = True) -> dict:
        """Everything to rebuild the agent: sizes, config, loss (networks, targets, log-alpha)
        and, unless ``optimizers=False`` (a policy snapshot), the optimizer states."""
        state = {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "sparse": self.sparse,
            "config": asdict(self.config),
            "loss": self.loss.state_dict(),
        }
        if optimizers:
            state["optimizers"] = {k: o.state_dict() for k, o in self.optimizers.items()}
        return state

    @classmethod
    def from_state_dict(cls, state: dict, **kwargs) -> SACAgent:
        """The agent of :meth:`state_dict` (optimizer states too, when saved), ``kwargs`` passed
        on to the constructor. The optimizer states are copied: torch's ``load_state_dict``
        keeps same-device tensors as they are, so an agent rebuilt from another's in-memory
        state would share its Adam moments."""
        config = cls.config_class.from_dict(state["config"])
        sparse = state.get("sparse", False)
        agent = cls(state["obs_dim"], state["action_dim"], config, sparse=sparse, **kwargs)
        agent.loss.load_state_dict(state["loss"])
        for key, optimizer_state in state.get("optimizers", {}).items():
            agent.optimizers[key].load_state_dict(copy.deepcopy(optimizer_state))
        return agent
