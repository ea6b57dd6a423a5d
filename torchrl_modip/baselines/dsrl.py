"""DSRL (Wagenmaker et al., 2025, "Steering Your Diffusion Policy with Latent Space RL"): SAC
over the initial noise of a frozen BC diffusion policy.

    python -m torchrl_modip.baselines.dsrl task=<task> run_dir=<dir>
        init_from=<MODIP run dir or checkpoint past its BC stage> [dataset=<id or path>]
        [dataset_kind=...] [dataset_root=...] [total_steps=1000000] [seed=0]
        [eval_every=10000] [eval_episodes=<task's>] [max_episode_steps=<task's>]
        [max_noise=1.5] [ddim_steps=<the DP's K>] [utd=10] [warmup=1000] [hidden=[256,256]]
        [batch_size=256] [resume=false] [progress=true] [threads=1]

Why: DSRL is the peer that improves a BC diffusion policy online without touching its weights,
so the comparison runs it from the same BC as MODIP (the MODIP run's frozen BC actor and
encoder, :mod:`torchrl_modip.baselines.pretrained`), on the same data, budget and evaluation.

What it is:

- **The DP as a deterministic map from noise to actions.** The DDPM is sampled with DDIM at
  eta=0 on its own trained ε-network and schedule (``DiffusionChunkPolicy.
  sample_chunks_from_noise``, over ``ddim_steps`` of its K steps), so the chunk is a function
  of (state, initial noise ``w``). The map lives in the env (:class:`NoiseToAction`, a TorchRL
  ``Transform``): the agent's action is ``w / max_noise`` in [-1, 1]^{H·A}, the env receives the
  chunk's first action. **Chunks**: one chunk per env step, its first action executed
  (receding horizon, as the project's DP actor acts), so an RL transition is an env step and
  the critic, replay and evaluation are those of every other method here.
- **The noise policy** is SAC (:class:`~torchrl_modip.baselines.SACAgent`: TorchRL's ``SACLoss``,
  a tanh-Gaussian actor, two critics on (state, noise)) on the online transitions; its tanh
  output scaled by ``max_noise`` bounds the noise to [-max_noise, max_noise] as DSRL's
  ``action_magnitude`` does (1.5 here; DSRL's configs use 1 to 2.5). ``utd`` SAC steps per env
  step (10, as RLPD here: DSRL runs a high UTD, and 20 halves the steps per second on CPU).
  The first ``warmup`` env steps act with uniform noise in the box (the DP's own behaviour,
  roughly) and take no update.
- **DSRL-SAC, not DSRL-NA.** Noise aliasing (a critic over actions trained on transitions, a
  noise critic distilled from it) is DSRL's variant for learning from data whose noise is not
  known, i.e. offline data; online, every transition carries the noise that made it, and the
  paper's online results use DSRL-SAC. The offline dataset is read (and checked against the
  env) but not replayed: its transitions have no noise.

Evaluation: the deterministic SAC read-out (``tanh(loc)``) through the same map, so the policy
evaluated is a deterministic function of the state. The run (``log.csv``, ``last.pt``,
``results.json`` with ``"method": "dsrl"`` and ``"init_from": {"path", "fingerprint"}``,
``resume=true``, SIGTERM) is :func:`torchrl_modip.baselines.online.train_online`'s; a resumed
run reloads ``init_from`` and refuses it when its fingerprint differs from the one it began with.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, TensorDictReplayBuffer
from torchrl.envs import EnvBase, Transform

from torchrl_modip.baselines.online import COMMON_USAGE, baseline_main, train_online
from torchrl_modip.baselines.pretrained import PretrainedDP, load_pretrained_dp
from torchrl_modip.baselines.sac import SAC_LOSS_NAMES, SACAgent, SACConfig
from torchrl_modip.cli import list_of
from torchrl_modip.training.config import TaskConfig

USAGE = (
    f"usage: python -m torchrl_modip.baselines.dsrl {COMMON_USAGE} init_from=<MODIP run> "
    "[max_noise=1.5] [ddim_steps=K] [utd=10] [warmup=1000] [hidden=[256,256]] [batch_size=256]"
)


@dataclass(frozen=True)
class DSRLConfig(SACConfig):
    """SAC over the noise (SAC's defaults) plus DSRL's settings (module docstring)."""

    init_from: str = ""
    max_noise: float = 1.5
    ddim_steps: int | None = None  # None: all K trained steps
    utd: int = 10
    warmup: int = 1000

    def check(self) -> None:
        """ValueError naming a setting DSRL cannot run with."""
        if not self.init_from:
            raise ValueError(
                "init_from=<a MODIP run directory or checkpoint past its BC stage> is required"
            )
        if self.max_noise <= 0 or self.utd < 1 or self.warmup < 0:
            raise ValueError(
                f"max_noise must be > 0, utd >= 1 and warmup >= 0, got {self.max_noise}, "
                f"{self.utd}, {self.warmup}"
            )


class NoiseToAction(Transform):
    """The env's action becomes the DP's initial noise: an agent action ``u`` in [-1, 1]^{H·A}
    is the noise ``w = max_noise · u``, and the env receives the first action of the DDIM chunk
    of ``w`` at the current observation (module docstring)."""

    def __init__(self, dp: PretrainedDP, max_noise: float, steps: int | None = None):
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.dp, self.max_noise, self.steps = dp, max_noise, steps

    @torch.no_grad()
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        noise = tensordict.get("action") * self.max_noise
        chunk = self.dp.chunk_from_noise(tensordict.get("observation"), noise, self.steps)
        tensordict = tensordict.clone(False)  # the agent's action stays in the rollout
        tensordict.set("action", chunk[..., 0, :])
        return tensordict

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        action_spec = action_spec.clone()
        env_action = action_spec["action"]
        shape = (*env_action.shape[:-1], self.dp.noise_dim)
        action_spec["action"] = Bounded(-1.0, 1.0, shape=shape, device=env_action.device)
        return action_spec


class DSRLAgent(SACAgent):
    """SAC over the noise of a frozen :class:`PretrainedDP`, and the learner
    :func:`~torchrl_modip.baselines.online.train_online` drives."""

    config_class = DSRLConfig
    method = "dsrl"
    random_warmup = True
    loss_names = SAC_LOSS_NAMES

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        config: DSRLConfig,
        *,
        sparse: bool = False,
        dp: PretrainedDP,
    ):
        """``action_dim`` is the noise's size, ``dp.noise_dim``."""
        config.check()
        if action_dim != dp.noise_dim:
            raise ValueError(f"the noise has {dp.noise_dim} dims, not {action_dim}")
        super().__init__(obs_dim, action_dim, config, sparse=sparse)
        self.dp = dp.requires_grad_(False).eval()
        self.warmup, self.updates_per_step = config.warmup, config.utd
        self.policy = self.eval_policy = self.actor

    def learn(
        self, offline: TensorDictReplayBuffer, online: TensorDictReplayBuffer
    ) -> TensorDictBase:
        """``utd`` SAC steps on online minibatches; the mean of their loss terms."""
        cfg = self.config
        total = None
        for _ in range(cfg.utd):
            out = self.update(online.sample(cfg.batch_size))
            total = out if total is None else total + out
        return total / cfg.utd

    def noise_transform(self) -> NoiseToAction:
        return NoiseToAction(self.dp, self.config.max_noise, self.config.ddim_steps)

    def prepare_env(self, env: EnvBase) -> EnvBase:
        env.append_transform(self.noise_transform())
        return env

    def results(self) -> dict:
        return {"init_from": self.dp.init_from()}

    def state_dict(self, *, optimizers: bool = True) -> dict:
        return {**super().state_dict(optimizers=optimizers), "dp": self.dp.init_from()}

    @classmethod
    def from_state_dict(cls, state: dict, **kwargs) -> DSRLAgent:
        """The agent of :meth:`state_dict`, its DP reloaded from ``init_from`` (``kwargs["dp"]``
        when given); ValueError when that DP is not the one the run began with."""
        dp = kwargs.pop("dp", None) or load_pretrained_dp(state["config"]["init_from"])
        if dp.fingerprint() != state["dp"]["fingerprint"]:
            raise ValueError(
                f"init_from: {dp.source} now holds another DP (fingerprint {dp.fingerprint()}) "
                f"than the run began with ({state['dp']['fingerprint']})"
            )
        return super().from_state_dict(state, dp=dp, **kwargs)


def train_dsrl(
    task: TaskConfig, run_dir: str | Path, *, config: DSRLConfig = DSRLConfig(), **kwargs
) -> dict | None:
    """Run DSRL on ``task`` (module docstring); ``kwargs``: ``train_online``'s ``total_steps``,
    ``seed``, ``eval_every``, ``resume``, ``progress``. Returns the content of
    ``results.json`` (``None`` when a resumed run had nothing left to do)."""
    config.check()

    def build(obs_dim: int, action_dim: int, task: TaskConfig) -> DSRLAgent:
        dp = load_pretrained_dp(config.init_from)
        dp.check_fits(obs_dim, action_dim)
        return DSRLAgent(obs_dim, dp.noise_dim, config, sparse=task.sparse, dp=dp)

    return train_online(task, run_dir, build=build, restore=DSRLAgent.from_state_dict, **kwargs)


CONFIG_ARGS: dict[str, Callable[[str], object]] = {
    "init_from": str,
    "max_noise": float,
    "ddim_steps": int,
    "utd": int,
    "warmup": int,
    "hidden": list_of(int),
    "batch_size": int,
}


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 when done, 2 with one ``dsrl: error: ...`` line on a usage or data error."""
    return baseline_main(
        "dsrl",
        argv,
        usage=USAGE,
        doc=__doc__,
        config_args=CONFIG_ARGS,
        make_config=DSRLConfig.from_dict,
        train=train_dsrl,
    )


if __name__ == "__main__":
    sys.exit(main())
