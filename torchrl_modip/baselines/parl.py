"""PA-RL (Mark et al., 2024, "Policy Agnostic RL"): a critic picks and refines the diffusion
policy's own samples, and the DP is trained to imitate the picks.

    python -m torchrl_modip.baselines.parl task=<task> run_dir=<dir>
        init_from=<MODIP run dir or checkpoint past its BC stage> [dataset=<id or path>]
        [dataset_kind=...] [dataset_root=...] [total_steps=1000000] [seed=0]
        [eval_every=10000] [eval_episodes=<task's>] [max_episode_steps=<task's>]
        [num_samples=16] [top_k=4] [refine_steps=5] [refine_lr=0.05] [target_samples=4]
        [utd=5] [warmup=1000] [hidden=[256,256]] [num_qvalue_nets=2] [num_min_q=2]
        [batch_size=256] [distill_batch=64] [dp_lr=1e-4] [reward_offset=<-1 on sparse, else 0>]
        [resume=false] [progress=true] [threads=1]

Why: PA-RL is the peer that fine-tunes a BC diffusion policy with a critic while training the
DP only with its own supervised loss, the closest method to MODIP's distillation without a
world model or planner. It starts from the same BC as MODIP (the MODIP run's frozen BC actor
and encoder, :mod:`torchrl_modip.baselines.pretrained`; the encoder stays frozen, the DP
trains), on the same data, budget and evaluation.

What it is, per env step past the ``warmup`` (the DP acts from step 0; during the warm-up the
critic, untrained, picks among its samples, so the DP's own behaviour fills the online buffer):

- **Critic**: an ensemble of ``num_qvalue_nets`` LayerNorm Q nets on (state, action)
  (``baselines.make_qvalue``, vmapped with target copies in a TorchRL ``LossModule``,
  ``SoftUpdate``), ``utd`` TD(0) steps on minibatches half offline, half online (RLPD's
  symmetric sampling, with its ``r - 1`` on sparse tasks). The target's next action is the best
  of ``target_samples`` DP samples under the target nets' mean, valued by the min over
  ``num_min_q`` of them. Not Cal-QL: Cal-QL's conservative term is an offline pretraining
  device (here the critic starts at random with the offline data in its replay, as RLPD's
  does), and it needs log-likelihoods or a log-sum-exp over actions the DP does not give.
- **Policy improvement** (PA-RL's global then local optimisation) on ``distill_batch`` states
  of the same mixed minibatches: ``num_samples`` DP chunks per state, the ``top_k`` by the
  ensemble's mean Q of their first action, each first action refined by ``refine_steps``
  steps of gradient ascent on Q (step ``refine_lr``, clipped to [-1, 1]); the best of the
  refined actions and the unrefined samples is the target.
- **Distillation**: one ``DiffusionBCLoss`` step (the DP's denoising loss, Eq. (4)) toward the
  target chunks, Adam at ``dp_lr``.
- **Acting**: the DP's argmax-over-critic sample (``num_samples`` chunks, the best first
  action by the ensemble's mean Q), in collection and in evaluation alike (a DP has no mode;
  the evaluation seeds torch per episode, so its results repeat).

**Chunks**: one chunk per env step, its first action executed (receding horizon, as the
project's DP actor acts); the critic is over single actions, so improvement changes the first
action of the chosen chunk and keeps the rest of that sample as the DP drew it.

The run (``log.csv``, ``last.pt``, ``results.json`` with ``"method": "parl"`` and
``"init_from": {"path", "fingerprint"}`` of the DP it started from, ``resume=true``, SIGTERM)
is :func:`torchrl_modip.baselines.online.train_online`'s.
"""

from __future__ import annotations

import copy
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import ValueOperator
from torchrl.objectives import LossModule, SoftUpdate

from torchrl_modip.baselines.online import (
    COMMON_USAGE,
    baseline_main,
    sample_symmetric,
    train_online,
)
from torchrl_modip.baselines.pretrained import PretrainedDP, load_pretrained_dp
from torchrl_modip.baselines.sac import make_qvalue
from torchrl_modip.cli import list_of
from torchrl_modip.modules import make_chunk_actor
from torchrl_modip.objectives import DiffusionBCLoss
from torchrl_modip.training.config import TaskConfig

USAGE = (
    f"usage: python -m torchrl_modip.baselines.parl {COMMON_USAGE} init_from=<MODIP run> "
    "[num_samples=16] [top_k=4] [refine_steps=5] [refine_lr=0.05] [target_samples=4] [utd=5] "
    "[warmup=1000] [hidden=[256,256]] [num_qvalue_nets=2] [num_min_q=2] [batch_size=256] "
    "[distill_batch=64] [dp_lr=1e-4] [reward_offset=X]"
)
LOSS_NAMES = ("loss_qvalue", "loss_diffusion", "q_sampled", "q_chosen")


@dataclass(frozen=True)
class PARLConfig:
    """PA-RL's settings (module docstring). ``reward_offset=None``: -1 on sparse tasks, else 0."""

    init_from: str = ""
    num_samples: int = 16
    top_k: int = 4
    refine_steps: int = 5
    refine_lr: float = 0.05
    target_samples: int = 4
    utd: int = 5
    warmup: int = 1000
    hidden: tuple[int, ...] = (256, 256)
    num_qvalue_nets: int = 2
    num_min_q: int = 2
    batch_size: int = 256
    distill_batch: int = 64
    lr: float = 3e-4
    dp_lr: float = 1e-4
    gamma: float = 0.99
    tau: float = 0.005
    reward_offset: float | None = None

    @classmethod
    def from_dict(cls, values: dict) -> PARLConfig:
        """The config of ``asdict(config)`` (a checkpoint's): lists back to tuples."""
        hidden = {"hidden": tuple(values["hidden"])} if "hidden" in values else {}
        return cls(**{**values, **hidden})

    def check(self) -> None:
        """ValueError naming a setting PA-RL cannot run with."""
        if not self.init_from:
            raise ValueError(
                "init_from=<a MODIP run directory or checkpoint past its BC stage> is required"
            )
        if not 1 <= self.top_k <= self.num_samples:
            raise ValueError(f"top_k must be in [1, num_samples={self.num_samples}]")
        if not 1 <= self.num_min_q <= self.num_qvalue_nets:
            raise ValueError(f"num_min_q must be in [1, num_qvalue_nets={self.num_qvalue_nets}]")
        if self.batch_size % 2 or self.distill_batch > self.batch_size or self.utd < 1:
            raise ValueError(
                "batch_size must be even, distill_batch <= batch_size and utd >= 1, got "
                f"{self.batch_size}, {self.distill_batch}, {self.utd}"
            )


class QEnsemble(LossModule):
    """``num_qvalue_nets`` copies of one ``ValueOperator`` (each initialised afresh) and their
    delayed targets, as ``SACLoss`` keeps its critics; :meth:`q` evaluates them all at once."""

    qvalue_network: ValueOperator
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(self, qvalue: ValueOperator, num_qvalue_nets: int):
        super().__init__()
        self.convert_to_functional(
            qvalue, "qvalue_network", num_qvalue_nets, create_target_params=True
        )
        self.num_qvalue_nets = num_qvalue_nets

    def q(self, observation: Tensor, action: Tensor, *, target: bool = False) -> Tensor:
        """Every net's Q ``[n, ..., 1]`` (the target nets' with ``target=True``)."""
        params = self.target_qvalue_network_params if target else self.qvalue_network_params
        net = self.qvalue_network

        def one(p, x):
            with p.to_module(net):
                return net.module(x)

        return torch.vmap(one, (0, None), randomness="different")(
            params, torch.cat([observation, action], -1)
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TD loss: mean over nets and batch of ``(Q(s, a) - "target_value")²``."""
        q = self.q(tensordict["observation"], tensordict["action"])
        loss = (q - tensordict["target_value"]).pow(2).mean()
        return TensorDict(loss_qvalue=loss)


class ArgmaxSample(nn.Module):
    """``observation -> action``: the first action of the best of ``num_samples`` DP chunks by
    the critic ensemble's mean Q (:meth:`PARLAgent.best_chunks`)."""

    def __init__(self, agent: PARLAgent):
        super().__init__()
        self.__dict__["agent"] = agent  # not a submodule: the agent owns the networks

    def forward(self, observation: Tensor) -> Tensor:
        return self.agent.best_chunks(observation, self.agent.config.num_samples)[..., 0, :]


class PARLAgent:
    """The DP (trained), its frozen encoder, the critic ensemble, the losses and optimizers,
    and the learner :func:`~torchrl_modip.baselines.online.train_online` drives."""

    method = "parl"
    random_warmup = False  # the DP acts from the first step
    loss_names = LOSS_NAMES

    def __init__(
        self, obs_dim: int, action_dim: int, config: PARLConfig, *, sparse: bool, dp: PretrainedDP
    ):
        config.check()
        self.obs_dim, self.action_dim, self.config = obs_dim, action_dim, config
        self.sparse = sparse
        self.dp, self.start = dp.train(), dp.init_from()  # the DP as it began, for the results
        self.warmup, self.updates_per_step = config.warmup, config.utd
        qvalue = make_qvalue(obs_dim, action_dim, hidden=config.hidden, layer_norm=True)
        self.critic = QEnsemble(qvalue, config.num_qvalue_nets)
        self.target_update = SoftUpdate(self.critic, tau=config.tau)
        self.distill = DiffusionBCLoss(make_chunk_actor(dp.dp, in_key="cond"))
        self.distill.set_keys(cond="cond")
        critic_params = list(self.critic.qvalue_network_params.values(True, True))
        self.optimizers = {
            "qvalue": torch.optim.Adam(critic_params, lr=config.lr),
            "dp": torch.optim.Adam(dp.dp.parameters(), lr=config.dp_lr),
        }
        self.policy = self.eval_policy = TensorDictModule(
            ArgmaxSample(self), in_keys=["observation"], out_keys=["action"]
        )

    @property
    def reward_offset(self) -> float:
        offset = self.config.reward_offset
        return (-1.0 if self.sparse else 0.0) if offset is None else offset

    def mean_q(self, observation: Tensor, action: Tensor, *, target: bool = False) -> Tensor:
        """The ensemble's mean Q ``[...]``."""
        return self.critic.q(observation, action, target=target).mean(0).squeeze(-1)

    @torch.no_grad()
    def sample_scored(self, observation: Tensor, n: int, *, target: bool = False):
        """``n`` DP chunks per state ``[B, n, H, A]`` and the mean Q of their first actions."""
        chunks = self.dp.dp.sample_chunks(self.dp.cond(observation), n)
        obs = observation.unsqueeze(-2).expand(*chunks.shape[:-2], observation.shape[-1])
        return chunks, self.mean_q(obs, chunks[..., 0, :], target=target)

    def best_chunks(self, observation: Tensor, n: int, *, target: bool = False) -> Tensor:
        """The best of ``n`` DP chunks per state by the mean Q of their first action."""
        chunks, q = self.sample_scored(observation, n, target=target)
        index = q.argmax(-1)[..., None, None, None].expand(*q.shape[:-1], 1, *chunks.shape[-2:])
        return chunks.gather(-3, index).squeeze(-3)

    def improve(self, observation: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """PA-RL's targets at ``observation [B, obs_dim]``: the chosen chunks ``[B, H, A]``,
        the mean Q of the best plain sample and of the chosen first action (module docstring)."""
        cfg = self.config
        chunks, q = self.sample_scored(observation, cfg.num_samples)
        top = q.topk(cfg.top_k, dim=-1)
        index = top.indices[..., None, None].expand(-1, -1, *chunks.shape[-2:])
        candidates = chunks.gather(1, index)  # [B, k, H, A]
        obs = observation.unsqueeze(1).expand(-1, cfg.top_k, -1)
        action = candidates[..., 0, :].clone()
        for _ in range(cfg.refine_steps):
            action.requires_grad_(True)
            (grad,) = torch.autograd.grad(self.mean_q(obs, action).sum(), action)
            action = (action + cfg.refine_lr * grad).clamp(-1.0, 1.0).detach()
        with torch.no_grad():
            refined_q = self.mean_q(obs, action)
            better = refined_q > top.values  # keep a sample whose refinement lowered Q
            action = torch.where(better[..., None], action, candidates[..., 0, :])
            chosen_q, best = torch.maximum(refined_q, top.values).max(-1)
            rows = torch.arange(len(observation))
            target = candidates[rows, best].clone()
            target[:, 0] = action[rows, best]
        return target, top.values[:, 0], chosen_q

    @torch.no_grad()
    def target_value(self, batch: TensorDictBase) -> Tensor:
        """``r + offset + gamma (1 - terminated) min_{subset} Q'(s', a')`` ``[..., 1]``."""
        cfg, next_obs = self.config, batch["next", "observation"]
        next_action = self.best_chunks(next_obs, cfg.target_samples, target=True)[..., 0, :]
        q = self.critic.q(next_obs, next_action, target=True)
        subset = torch.randperm(cfg.num_qvalue_nets)[: cfg.num_min_q]
        value = q[subset].min(0).values
        reward = batch["next", "reward"] + self.reward_offset
        alive = (~batch["next", "terminated"]).to(value.dtype)
        return reward + cfg.gamma * alive * value

    def learn(
        self, offline: TensorDictReplayBuffer, online: TensorDictReplayBuffer
    ) -> TensorDictBase:
        """One env step's worth: ``utd`` critic steps, then one improvement and distillation step
        on the first ``distill_batch`` states of the last minibatch (half offline, half online
        when ``distill_batch`` is ``batch_size``)."""
        cfg = self.config
        batches = sample_symmetric(offline, online, cfg.utd, cfg.batch_size)
        losses = []
        for batch in batches.unbind(0):
            batch = batch.set("target_value", self.target_value(batch))
            loss = self.critic(batch)["loss_qvalue"]
            loss.backward()
            self.optimizers["qvalue"].step()
            self.optimizers["qvalue"].zero_grad(set_to_none=True)
            self.target_update.step()
            losses.append(loss.detach())
        half = cfg.distill_batch // 2  # as many offline as online states
        observation = torch.cat([batch["observation"][:half], batch["observation"][-half:]])
        target, q_sampled, q_chosen = self.improve(observation)
        td = TensorDict(cond=self.dp.cond(observation), action_chunk=target)
        loss_dp = self.distill(td)["loss_diffusion"]
        loss_dp.backward()
        self.optimizers["dp"].step()
        self.optimizers["dp"].zero_grad(set_to_none=True)
        return TensorDict(
            loss_qvalue=torch.stack(losses).mean(),
            loss_diffusion=loss_dp.detach(),
            q_sampled=q_sampled.mean(),
            q_chosen=q_chosen.mean(),
        )

    def prepare_env(self, env: EnvBase) -> EnvBase:
        return env

    def results(self) -> dict:
        return {"init_from": self.start}

    def state_dict(self) -> dict:
        """Sizes, config, the DP it began from, the trained DP, critics and optimizers."""
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "sparse": self.sparse,
            "config": asdict(self.config),
            "start": self.start,
            "dp": self.dp.dp.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
        }

    @classmethod
    def from_state_dict(cls, state: dict, dp: PretrainedDP | None = None) -> PARLAgent:
        """The agent of :meth:`state_dict`; its DP's structure and encoder are reloaded from
        ``init_from`` (or ``dp``) and refused when that is not the DP the run began with."""
        config = PARLConfig.from_dict(state["config"])
        dp = dp or load_pretrained_dp(config.init_from)
        if dp.fingerprint() != state["start"]["fingerprint"]:
            raise ValueError(
                f"init_from: {dp.source} now holds another DP (fingerprint {dp.fingerprint()}) "
                f"than the run began with ({state['start']['fingerprint']})"
            )
        agent = cls(state["obs_dim"], state["action_dim"], config, sparse=state["sparse"], dp=dp)
        agent.dp.dp.load_state_dict(state["dp"])
        agent.critic.load_state_dict(state["critic"])
        for key, optimizer_state in state["optimizers"].items():
            agent.optimizers[key].load_state_dict(copy.deepcopy(optimizer_state))
        agent.start = state["start"]
        return agent


def train_parl(
    task: TaskConfig, run_dir: str | Path, *, config: PARLConfig = PARLConfig(), **kwargs
) -> dict | None:
    """Run PA-RL on ``task`` (module docstring); ``kwargs``: ``train_online``'s ``total_steps``,
    ``seed``, ``eval_every``, ``resume``, ``progress``. Returns the content of
    ``results.json`` (``None`` when a resumed run had nothing left to do)."""
    config.check()

    def build(obs_dim: int, action_dim: int, task: TaskConfig) -> PARLAgent:
        dp = load_pretrained_dp(config.init_from)
        dp.check_fits(obs_dim, action_dim)
        return PARLAgent(obs_dim, action_dim, config, sparse=task.sparse, dp=dp)

    return train_online(task, run_dir, build=build, restore=PARLAgent.from_state_dict, **kwargs)


CONFIG_ARGS: dict[str, Callable[[str], object]] = {
    "init_from": str,
    "num_samples": int,
    "top_k": int,
    "refine_steps": int,
    "refine_lr": float,
    "target_samples": int,
    "utd": int,
    "warmup": int,
    "hidden": list_of(int),
    "num_qvalue_nets": int,
    "num_min_q": int,
    "batch_size": int,
    "distill_batch": int,
    "dp_lr": float,
    "reward_offset": float,
}


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 when done, 2 with one ``parl: error: ...`` line on a usage or data error."""
    return baseline_main(
        "parl",
        argv,
        usage=USAGE,
        doc=__doc__,
        config_args=CONFIG_ARGS,
        make_config=PARLConfig.from_dict,
        train=train_parl,
    )


if __name__ == "__main__":
    sys.exit(main())
