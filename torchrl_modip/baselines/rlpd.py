"""RLPD (Ball et al., 2023): SAC learned online from scratch, the offline data in its replay.

    python -m torchrl_modip.baselines.rlpd task=<task> run_dir=<dir> [dataset=<id or path>]
        [dataset_kind=minari|d4rl_hdf5|robomimic_hdf5] [dataset_root=<minari root>]
        [total_steps=1000000] [utd=10] [seed=0] [eval_every=10000] [eval_episodes=<task's>]
        [max_episode_steps=<task's>] [warmup=1000] [hidden=[256,256]]
        [critic_hidden=<3 layers on sparse tasks, else hidden>] [batch_size=256]
        [num_qvalue_nets=10] [num_min_q=2] [backup_entropy=<not sparse>]
        [reward_offset=<-1 on sparse tasks, else 0>] [layer_norm=true] [resume=false]
        [progress=true] [threads=1]

Why: this is what a user would pick instead of MODIP for offline-to-online fine-tuning, so the
comparison runs it on the same data, the same env-step budget and the same evaluation. RLPD's
recipe, as in the authors' code (``ikostrikov/rlpd``: ``configs/rlpd_config.py``,
``SACLearner``, ``train_finetuning.py``) and paper (Sec. 4, App. C):

- **Symmetric sampling**: every minibatch is exactly half offline, half online transitions,
  drawn uniformly (with replacement) from two TorchRL replay buffers (``sample_symmetric``).
- **LayerNorm critics** (``Linear -> LayerNorm -> ReLU``) and an **ensemble** of 10 Q nets;
  the TD target takes the min over a random subset of 2 target nets (REDQ's M), drawn anew for
  every critic step; the actor maximises the ensemble's *mean* Q. Critics have 3 hidden layers
  on sparse tasks (RLPD's Antmaze/Adroit setting), 2 on dense ones.
- **High update-to-data**: per env step, ``utd`` critic steps on ``utd`` separate minibatches
  (each followed by the target update), then one actor and one temperature step on the last
  minibatch. UTD 10: the paper's 20 costs twice the wall time, which on CPU is 4x a MODIP
  run's (hopper: 0.55 env steps/s at UTD 20, 0.97 at UTD 10, one thread of a shared 2-core
  machine); ``utd=20`` is the paper's setting.
- **No offline pretraining**: networks start at random; the offline data is only in the buffer.
  The first ``warmup`` env steps take uniform random actions and no updates: 1,000 (with
  offline data in the buffer the updates need not wait for a large online buffer).
- **Sparse tasks** (robosuite, kitchen: reward = success flag or subtask count): rewards are
  shifted by ``reward_offset = -1`` in every minibatch (offline and online), RLPD's ``r - 1``
  for Antmaze (-1 per step until success), and the entropy term is left out of the TD target
  (``backup_entropy``), as its README runs Antmaze and Adroit-binary.
- **Entropy auto-tuning** toward RLPD's target ``-action_dim / 2``.

The earlier settings of this entry point stay reachable: ``utd=5 warmup=5000 reward_offset=0
critic_hidden=[256,256]``.

TorchRL's ``SACLoss`` takes ``num_qvalue_nets`` but reduces with the min over *all* nets, in the
target and in the actor loss, and always backs up the entropy. :class:`RLPDLoss` is ``SACLoss``
with those two reductions replaced (subset min in the target, ensemble mean for the actor); the
networks, vmapped ensemble, delayed target parameters, temperature and TD(0) estimator are
``SACLoss``'s own, and :class:`RLPDAgent` is :class:`~torchrl_modip.baselines.SACAgent` with
this loss and the UTD update.

The run (evaluation, ``log.csv``, ``last.pt``, ``results.json`` with ``"method": "rlpd"``,
``resume=true``, SIGTERM) is :func:`torchrl_modip.baselines.online.train_online`'s.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives import SACLoss

from torchrl_modip.baselines.online import (
    COMMON_USAGE,
    baseline_main,
    make_offline_buffer,
    sample_symmetric,
    train_online,
)
from torchrl_modip.baselines.sac import SAC_LOSS_NAMES, SACAgent, SACConfig, action_spec
from torchrl_modip.cli import boolean, list_of
from torchrl_modip.training.config import TaskConfig

__all__ = [
    "RLPDAgent",
    "RLPDConfig",
    "RLPDLoss",
    "main",
    "make_offline_buffer",
    "sample_symmetric",
    "train_rlpd",
]

USAGE = (
    f"usage: python -m torchrl_modip.baselines.rlpd {COMMON_USAGE} [utd=10] [warmup=1000] "
    "[hidden=[256,256]] [critic_hidden=[...]] [batch_size=256] [num_qvalue_nets=10] "
    "[num_min_q=2] [backup_entropy=true|false] [reward_offset=X] [layer_norm=true]"
)


@dataclass(frozen=True)
class RLPDConfig(SACConfig):
    """RLPD's settings over SAC's (module docstring). ``None`` means: by the task's reward,
    ``critic_hidden`` 3 layers of ``hidden``'s width on sparse tasks (else ``hidden``),
    ``backup_entropy`` on dense tasks only, ``reward_offset`` -1 on sparse tasks (else 0)."""

    layer_norm: bool = True
    num_qvalue_nets: int = 10
    num_min_q: int = 2
    utd: int = 10
    backup_entropy: bool | None = None
    reward_offset: float | None = None
    warmup: int = 1000

    def check(self) -> None:
        """ValueError naming a setting RLPD cannot run with."""
        if self.batch_size < 2 or self.batch_size % 2:
            raise ValueError(
                f"batch_size must be even (half offline, half online), got {self.batch_size}"
            )
        if not 1 <= self.num_min_q <= self.num_qvalue_nets:
            raise ValueError(
                f"num_min_q must be in [1, num_qvalue_nets={self.num_qvalue_nets}], "
                f"got {self.num_min_q}"
            )
        if self.utd < 1 or self.warmup < 0:
            raise ValueError(f"utd must be >= 1 and warmup >= 0, got {self.utd}, {self.warmup}")


class RLPDLoss(SACLoss):
    """``SACLoss`` with RLPD's reductions: the TD target is the min over ``num_min_q`` target
    nets drawn at random at each call (entropy term only if ``backup_entropy``), and the actor
    maximises the mean over the whole ensemble. Everything else is ``SACLoss``'s."""

    def __init__(self, *args, num_min_q: int = 2, backup_entropy: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.num_min_q, self.backup_entropy = num_min_q, backup_entropy

    def _compute_target_v2(self, tensordict: TensorDictBase) -> torch.Tensor:
        with torch.no_grad():
            next_td = tensordict.get("next").copy()
            with (
                set_exploration_type(ExplorationType.RANDOM),
                self.actor_network_params.to_module(
                    self.actor_network, preserve_module_state=False
                ),
            ):
                action, log_prob = rsample_and_log_prob(self.actor_network.get_dist(next_td))
            next_td.set(self.tensor_keys.action, action)
            subset = torch.randperm(self.num_qvalue_nets)[: self.num_min_q]
            q = self._vmap_qnetworkN0(next_td, self.target_qvalue_network_params[subset])
            value = q.get(self.tensor_keys.state_action_value).min(0)[0]
            if self.backup_entropy:
                value = value - self._alpha * log_prob.reshape(value.shape)
            tensordict = tensordict.clone(False)
            tensordict.set(("next", self.value_estimator.tensor_keys.value), value)
            return self.value_estimator.value_estimate(tensordict).squeeze(-1)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
        ):
            action, log_prob = rsample_and_log_prob(self.actor_network.get_dist(tensordict))
        td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        td_q.set(self.tensor_keys.action, action)
        q = self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
        mean_q = q.get(self.tensor_keys.state_action_value).mean(0).squeeze(-1)
        return (self._alpha * log_prob - mean_q).mean(), {"log_prob": log_prob.detach()}


class RLPDAgent(SACAgent):
    """:class:`~torchrl_modip.baselines.SACAgent` with :class:`RLPDLoss` (a LayerNorm critic
    ensemble, no LayerNorm in the actor), fused Adam and RLPD's UTD update; also the learner
    :func:`~torchrl_modip.baselines.online.train_online` drives (``learn``). ``actor`` is the
    acting policy (a ``Collector`` can take it as is)."""

    config_class = RLPDConfig
    fused_adam = True
    method = "rlpd"
    random_warmup = True
    loss_names = SAC_LOSS_NAMES

    def __init__(self, obs_dim: int, action_dim: int, config: RLPDConfig, *, sparse: bool):
        config.check()
        super().__init__(obs_dim, action_dim, config, sparse=sparse)
        self.warmup, self.updates_per_step = config.warmup, config.utd
        self.policy = self.eval_policy = self.actor

    @property
    def critic_hidden(self) -> tuple[int, ...]:
        cfg = self.config
        if cfg.critic_hidden:
            return tuple(cfg.critic_hidden)
        return (cfg.hidden[0],) * 3 if self.sparse else tuple(cfg.hidden)

    @property
    def reward_offset(self) -> float:
        offset = self.config.reward_offset
        return (-1.0 if self.sparse else 0.0) if offset is None else offset

    def build_loss(self, actor: ProbabilisticActor, qvalue: ValueOperator) -> RLPDLoss:
        cfg = self.config
        loss = RLPDLoss(
            actor,
            qvalue,
            num_qvalue_nets=cfg.num_qvalue_nets,
            num_min_q=cfg.num_min_q,
            backup_entropy=not self.sparse if cfg.backup_entropy is None else cfg.backup_entropy,
            loss_function="l2",
            alpha_init=cfg.alpha_init,
            target_entropy=-self.action_dim / 2,
            action_spec=action_spec(self.action_dim),
            delay_qvalue=True,
        )
        loss.make_value_estimator(gamma=cfg.gamma)
        return loss

    def _step(self, loss: torch.Tensor, *names: str) -> None:
        loss.backward()
        for name in names:
            self.optimizers[name].step()
            self.optimizers[name].zero_grad(set_to_none=True)

    def update(self, batches: TensorDictBase) -> TensorDictBase:
        """One env step's worth of learning on ``batches`` ``[utd, B]``: a critic step and a
        target update per minibatch, then actor and temperature on the last one. Returns the
        detached terms (critic loss averaged over the ``utd`` steps), ``alpha``, ``entropy``."""
        critic_losses = []
        for batch in batches.unbind(0):
            loss_q, _ = self.loss.qvalue_v2_loss(batch)
            self._step(loss_q, "qvalue")
            self.target_update.step()
            critic_losses.append(loss_q.detach())
        loss_actor, meta = self.loss.actor_loss(batches[-1])
        loss_alpha = self.loss.alpha_loss(meta["log_prob"]).mean()
        self._step(loss_actor + loss_alpha, "actor", "alpha")
        return TensorDict(
            loss_actor=loss_actor.detach(),
            loss_qvalue=torch.stack(critic_losses).mean(),
            loss_alpha=loss_alpha.detach(),
            alpha=self.loss._alpha,
            entropy=-meta["log_prob"].mean(),
        )

    def shift_rewards(self, batches: TensorDictBase) -> TensorDictBase:
        """``batches`` with ``reward_offset`` added to every reward (a new reward tensor)."""
        if self.reward_offset:
            batches.set(("next", "reward"), batches["next", "reward"] + self.reward_offset)
        return batches

    def learn(
        self, offline: TensorDictReplayBuffer, online: TensorDictReplayBuffer
    ) -> TensorDictBase:
        """One env step's worth: ``utd`` symmetric minibatches, rewards shifted, :meth:`update`."""
        cfg = self.config
        batches = sample_symmetric(offline, online, cfg.utd, cfg.batch_size)
        return self.update(self.shift_rewards(batches))

    def prepare_env(self, env: EnvBase) -> EnvBase:
        return env

    def results(self) -> dict:
        return {"init_from": "none"}  # RLPD starts from random networks


def train_rlpd(
    task: TaskConfig,
    run_dir: str | Path,
    *,
    config: RLPDConfig = RLPDConfig(),
    **kwargs,
) -> dict | None:
    """Run RLPD on ``task`` (module docstring); ``kwargs``: ``train_online``'s ``total_steps``,
    ``seed``, ``eval_every``, ``resume``, ``progress``. Returns the content of
    ``results.json`` (``None`` when a resumed run had nothing left to do)."""
    config.check()
    return train_online(
        task,
        run_dir,
        build=lambda obs_dim, action_dim, task: RLPDAgent(
            obs_dim, action_dim, config, sparse=task.sparse
        ),
        restore=RLPDAgent.from_state_dict,
        **kwargs,
    )


CONFIG_ARGS: dict[str, Callable[[str], object]] = {
    "utd": int,
    "warmup": int,
    "hidden": list_of(int),
    "critic_hidden": list_of(int),
    "batch_size": int,
    "num_qvalue_nets": int,
    "num_min_q": int,
    "backup_entropy": boolean,
    "reward_offset": float,
    "layer_norm": boolean,
}


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 when done, 2 with one ``rlpd: error: ...`` line on a usage or data error."""
    return baseline_main(
        "rlpd",
        argv,
        usage=USAGE,
        doc=__doc__,
        config_args=CONFIG_ARGS,
        make_config=RLPDConfig.from_dict,
        train=train_rlpd,
    )


if __name__ == "__main__":
    sys.exit(main())
