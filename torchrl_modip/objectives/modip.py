"""MODIP's world-model and critic loss (paper Sec. 4.3, 4.4 and App. B).

One :class:`MODIPLoss` trains the latent world model (encoder, dynamics, reward head) and the
critic (Q, two V heads, two A heads) on slices of consecutive replay steps, in the layout of
TD-MPC2's ``update``: encode the first state, unroll the dynamics along the slice's actions, and
score every step of the rollout. The critic's TD target is *policy-independent* (Eq. (9)): it
bootstraps from the EMA value heads, so the default loss never queries (and never denoises) a
policy. ``policy_coupled=True`` gives the ``r + gamma Qbar(z', pi(z'))`` target of the paper's
training-cost ablation (Table 4).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from torchrl_modip.modules import get_chunk_policy
from torchrl_modip.objectives.keys import read_key

RHO_MEANS = ("kept", "reduced")
INDICATOR_VS = ("target", "q")


def _check_reading(rho: float, rho_means: str, indicator_vs: str) -> None:
    if not 0.0 <= rho <= 1.0 or rho_means not in RHO_MEANS or indicator_vs not in INDICATOR_VS:
        raise ValueError(
            f"need 0 <= rho <= 1, rho_means in {RHO_MEANS} and indicator_vs in {INDICATOR_VS}; "
            f"got rho={rho}, rho_means={rho_means!r}, indicator_vs={indicator_vs!r}"
        )


def value_advantage_loss(
    value: Tensor,
    advantage: Tensor,
    q: Tensor,
    target: Tensor,
    rho: float,
    *,
    rho_means: str = "kept",
    indicator_vs: str = "target",
) -> Tensor:
    """Elementwise AFU value–advantage loss ``Z(Upsilon - y, A)`` (App. B, Eqs. (11)–(14)).

    Works on any matching shapes, e.g. both heads stacked on a leading dim. ``q`` and ``target``
    are constants (the indicator is not differentiable; ``target`` is the TD target).
    ``Upsilon`` equals ``V`` in value; only its gradient differs where the indicator is on.

    Two readings of App. D's "gradient reduction varrho = 0.8" exist, and both are offered:

    * ``rho_means``: ``"kept"`` (default) reads ``rho`` as AFU's code does (its ``AFU`` class's
      ``gradient_reduction`` argument, default 0.8, is the fraction of V's gradient *kept* where
      the indicator is on; its trainer passes ``1 - rho`` with AFU's ``rho = 0.2``), i.e.
      Eq. (13) with ``varrho = 1 - rho``. ``"reduced"`` applies Eq. (13) literally with
      ``varrho = rho`` (only 20 % of the gradient kept at ``rho = 0.8``).
    * ``indicator_vs``: ``"target"`` (default) is AFU's code, ``I = 1[V + A < y]``; ``"q"`` is
      the paper's Eq. (14), ``I = 1[V + A < Q_omega]``.

    The defaults are the reading that learns the optimal value: on a one-state bandit (reward
    = action in [-1, 1], gamma = 0.5, V* = 2, behaviour value 0) they bring V within a few percent
    of V*, while the literal reading (``"reduced"``, ``"q"``) stays far below it
    (``test_value_advantage_reading_learns_optimal_value``; numbers in docs/design.md, "Which
    reading of ρ").
    """
    _check_reading(rho, rho_means, indicator_vs)
    reduction = 1.0 - rho if rho_means == "kept" else rho
    target = target.detach()
    compare = target if indicator_vs == "target" else q.detach()
    indicator = (value + advantage < compare).to(value.dtype)  # Eq. (14)
    upsilon = (1 - reduction * indicator) * value + reduction * indicator * value.detach()  # (13)
    x = upsilon - target
    return torch.where(x >= 0, (x + advantage) ** 2, x**2 + advantage**2)  # Eqs. (11)-(12)


def _n_step_target(
    reward: Tensor, alive: Tensor, bootstrap: Tensor, gamma: float, n: int
) -> Tensor:
    """``[B, T, 1]`` n-step targets within each slice from its rewards, ``1 - d`` and the
    bootstrap values at every next state (``MODIPLoss(td_steps=n)``)."""
    horizon, targets = reward.shape[1], []
    for t in range(horizon):
        ret, discount = torch.zeros_like(reward[:, 0]), torch.ones_like(reward[:, 0])
        for k in range(t, min(t + n, horizon)):
            ret = ret + discount * reward[:, k]
            discount = discount * gamma * alive[:, k]  # no reward or value after a termination
        targets.append(ret + discount * bootstrap[:, k])
    return torch.stack(targets, 1)


_OUT_KEYS = [
    "loss_consistency",
    "loss_reward",
    "loss_q",
    "loss_value",
    "td_target",
    "q",
    "value",
    "advantage",
]


class MODIPLoss(LossModule):
    r"""World-model + critic loss of MODIP, Eq. (3).

    Args:
        world_model (LatentWorldModel): encoder ``h``, dynamics ``f``, reward head ``R``
            (tensor methods ``encode``, ``next``, ``reward``, ``reward_logits``).
        critic (Critic): ``q(z, a)``, ``v(z)`` (two heads stacked on dim 0), ``advantage(z, a)``.

    Keyword Args:
        gamma: discount of the TD target.
        rollout_coef: ``lambda_roll``, weight ``lambda_roll^t`` of step ``t`` of the slice.
        consistency_coef, reward_coef, value_coef: ``lambda_cons, lambda_rew, lambda_value`` of
            Eq. (3). Every ``loss_*`` entry of the output is already multiplied by its
            coefficient, so ``sum(loss_*)`` (:meth:`total`) is Eq. (3).
        termination_coef: weight of ``loss_termination``, present only when the world model has
            a termination head (TD-MPC2's ``termination_coef``, 1).
        rho, rho_means, indicator_vs: App. D's "gradient reduction varrho" and which reading of
            Eqs. (13)–(14) applies it (see :func:`value_advantage_loss`; the defaults follow
            AFU's code: ``rho = 0.8`` of V's gradient is kept, the indicator compares with ``y``).
        td_steps: ``n`` of the TD target. ``1`` (the paper's Eq. (9)) bootstraps from the next
            state. ``n > 1`` sums the slice's next ``n`` rewards before bootstrapping,
            ``y_t = sum_{k<m} gamma^k r_{t+k} + gamma^m (1 - d) Vbar(hbar(s_{t+m}))`` with
            ``m = min(n, T - t)`` (the slice's end truncates the sum): the value reaches the
            returns' scale in fewer updates, at the price of bootstrapping the behaviour's own
            rewards (the target is no longer independent of the policy that made the data).
        policy_coupled: use the policy-coupled target of Table 4's ablation,
            ``y = r + gamma (1 - d) Qbar(zbar', a')`` with ``a'`` the first action of a chunk
            sampled from ``actor`` at ``zbar' = hbar(s')``.
        actor: chunk policy (or the ProbabilisticActor holding one); required iff
            ``policy_coupled``. It is queried, never trained, by this loss, so it is not
            registered as a submodule (its parameters are not in ``loss.parameters()``).

    Input: a TensorDict of batch ``[B, T]`` holding ``T`` consecutive TED steps of one episode
    (``T`` = planning horizon ``H``): ``observation``, ``action``, ``("next", "observation")``,
    ``("next", "reward")``, ``("next", "terminated")``. A slice of ``H`` steps carries ``H + 1``
    observations: ``s_0..s_{H-1}`` in ``observation`` and ``s_1..s_H`` in
    ``("next", "observation")``. It is not modified.

    What trains what (TD-MPC2's split; tested):

    * ``loss_consistency`` (Eq. (7)) -> encoder + dynamics. The rollout starts at
      ``z_0 = h(s_0)`` and its targets ``hbar(s_{t+1})`` use the EMA target encoder, no gradient.
    * ``loss_reward`` (Eq. (8)) -> encoder + dynamics + reward head, on the unrolled latents
      ``zhat_t``: MSE for dense rewards; if ``world_model.sparse_reward``, BCE-with-logits on
      ``r / r_max`` (``r_max = world_model.reward_max``: 1 for success flags, the number of
      subtasks on kitchen), whose prediction ``world_model.reward = r_max * sigmoid`` is on the
      env's scale. The TD target uses the same ``r`` and the planner the same ``reward``, so
      rewards and the terminal V add on one scale.
    * ``loss_termination`` (TD-MPC2's; only with a termination head) -> encoder + dynamics +
      termination head: BCE-with-logits of ``terminated`` from the unrolled latents
      ``zhat_{t+1}``, the latents the planner reads it at.
    * ``loss_q`` (Eq. (10)) -> Q net + encoder. Following the paper's ``Q(h_eta(s), a)``, Q sees
      the *encoded* states ``h(s_t)`` of the slice, not the unrolled latents TD-MPC2 uses;
      the gradient reaches the online encoder, as in TD-MPC2.
    * ``loss_value`` (Eq. (15)) -> V and A heads only: they see ``h(s_t)`` detached, so the
      AFU objective shapes the latent space only through Q.
    * ``loss_behaviour_value`` (only with a V_β head, ``Critic(behaviour_value=True)``) -> V_β
      only, on ``h(s_t)`` detached: MSE to ``r + gamma (1 - d) Vbar_β(hbar(s'))`` (n-step with
      ``td_steps``), the value of the policy that made the data. Weighted by ``value_coef``.
    * The TD target (Eq. (9)) is computed without gradient from the EMA encoder and EMA V heads
      (``min`` of the two heads). ``d`` is ``terminated``: a truncated step still bootstraps.

    Normalisation (TD-MPC2's): each per-step term is a mean over the batch (and over the latent
    dimension for the consistency loss); the terms are weighted by ``lambda_roll^t``, summed over
    ``t`` and divided by ``T``. The value-advantage loss is additionally averaged over its two
    heads (Eq. (15)).

    Target parameters: ``target_world_model_params`` (only its encoder is read) and
    ``target_critic_params`` (its V heads; its Q net too when ``policy_coupled``), updated by
    ``torchrl.objectives.SoftUpdate(loss, tau=...)``. Gradient clipping is left to the trainer.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_modip.modules import Critic, LatentWorldModel
        >>> from torchrl_modip.objectives import MODIPLoss
        >>> world_model = LatentWorldModel(11, 3, mlp_dim=64)
        >>> loss = MODIPLoss(world_model, Critic(50, 3, mlp_dim=64))
        >>> target_update = SoftUpdate(loss, tau=0.01)
        >>> B, T = 4, 3  # 4 slices of 3 consecutive steps
        >>> nxt = TensorDict(
        ...     observation=torch.randn(B, T, 11),
        ...     reward=torch.randn(B, T, 1),
        ...     terminated=torch.zeros(B, T, 1, dtype=torch.bool),
        ...     batch_size=[B, T],
        ... )
        >>> slices = TensorDict(
        ...     observation=torch.randn(B, T, 11), action=torch.zeros(B, T, 3), next=nxt,
        ...     batch_size=[B, T],
        ... )
        >>> out = loss(slices)
        >>> sorted(key for key in out.keys() if key.startswith("loss_"))
        ['loss_consistency', 'loss_q', 'loss_reward', 'loss_value']
        >>> loss.total(out).backward()  # Eq. (3)
        >>> target_update.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys; ``reward``, ``terminated`` and the next observation are read
        under ``"next"`` (TED layout).

        Attributes:
            observation: state ``s``. Defaults to ``"observation"``.
            action: action ``a``. Defaults to ``"action"``.
            reward: reward ``r``. Defaults to ``"reward"``.
            terminated: termination flag ``d``. Defaults to ``"terminated"``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    world_model: nn.Module
    world_model_params: TensorDictParams
    target_world_model_params: TensorDictParams
    critic: nn.Module
    critic_params: TensorDictParams
    target_critic_params: TensorDictParams

    out_keys = _OUT_KEYS

    def __init__(
        self,
        world_model: nn.Module,
        critic: nn.Module,
        *,
        gamma: float = 0.99,
        rollout_coef: float = 0.99,
        consistency_coef: float = 4.0,
        reward_coef: float = 0.5,
        value_coef: float = 0.1,
        termination_coef: float = 1.0,
        rho: float = 0.8,
        rho_means: str = "kept",
        indicator_vs: str = "target",
        td_steps: int = 1,
        policy_coupled: bool = False,
        actor: nn.Module | None = None,
    ) -> None:
        if policy_coupled != (actor is not None):
            raise ValueError(
                "MODIPLoss: pass an actor if and only if policy_coupled=True "
                f"(got policy_coupled={policy_coupled}, actor={type(actor).__name__})."
            )
        super().__init__()
        self.convert_to_functional(world_model, "world_model", create_target_params=True)
        self.convert_to_functional(critic, "critic", create_target_params=True)
        self.gamma = gamma
        self.rollout_coef = rollout_coef
        self.consistency_coef = consistency_coef
        self.reward_coef = reward_coef
        self.value_coef = value_coef
        self.termination_coef = termination_coef
        optional = {
            "loss_termination": world_model.termination_head is not None,
            "loss_behaviour_value": getattr(critic, "has_behaviour_value", False),
        }
        self.out_keys = [key for key, on in optional.items() if on] + _OUT_KEYS
        self.rho = rho
        self.rho_means, self.indicator_vs = rho_means, indicator_vs
        _check_reading(rho, rho_means, indicator_vs)
        if td_steps < 1:
            raise ValueError(f"MODIPLoss: td_steps must be >= 1, got {td_steps}")
        self.td_steps = td_steps
        self.policy_coupled = policy_coupled
        # Queried, not trained: kept out of the module tree (see class docstring).
        self.__dict__["chunk_policy"] = None if actor is None else get_chunk_policy(actor)
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        self._in_keys = [
            keys.observation,
            keys.action,
            ("next", keys.observation),
            ("next", keys.reward),
            ("next", keys.terminated),
        ]

    @property
    def in_keys(self) -> list[NestedKey]:
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @contextlib.contextmanager
    def independent_targets(self):
        """Eq. (9)'s targets within the block even when ``policy_coupled``: offline pretraining
        runs before the policy is cloned, whose draws would make the coupled target noise."""
        coupled, self.policy_coupled = self.policy_coupled, False
        try:
            yield self
        finally:
            self.policy_coupled = coupled

    @staticmethod
    def total(loss_td: TensorDictBase) -> Tensor:
        """Eq. (3): the sum of the (already weighted) ``loss_*`` entries of :meth:`forward`."""
        return sum(v for k, v in loss_td.items() if k.startswith("loss_"))

    def _step_weights(self, horizon: int, like: Tensor) -> Tensor:
        """``lambda_roll^t / T`` for ``t < T``: TD-MPC2's per-step weighting and normalisation."""
        t = torch.arange(horizon, device=like.device, dtype=like.dtype)
        return self.rollout_coef**t / horizon

    def _bootstrapped(self, reward: Tensor, alive: Tensor, bootstrap: Tensor) -> Tensor:
        if self.td_steps > 1:
            return _n_step_target(reward, alive, bootstrap, self.gamma, self.td_steps)
        return reward + self.gamma * alive * bootstrap

    @torch.no_grad()
    def _td_target(
        self, reward: Tensor, terminated: Tensor, next_z: Tensor
    ) -> tuple[Tensor, Tensor | None]:
        """TD targets from the EMA-encoded next states ``next_z = hbar(s')``: the critic's and,
        with a V_β head, V_β's own (bootstrapped from its EMA copy)."""
        with self.target_critic_params.to_module(self.critic, preserve_module_state=False):
            if self.policy_coupled:
                # first action of one chunk per next state: [B, T, 1, H_pi, A] -> [B, T, A]
                next_action = self.chunk_policy.sample_chunks(next_z, 1)[..., 0, 0, :]
                bootstrap = self.critic.q(next_z, next_action)
            else:
                bootstrap = self.critic.v(next_z).min(0).values
            behaviour = None
            if getattr(self.critic, "has_behaviour_value", False):
                behaviour = self.critic.behaviour_value(next_z)
        alive = 1 - terminated.to(reward.dtype)
        # Eq. (9): policy-independent TD target (coupled variant: Qbar(zbar', pi(zbar')) instead)
        target = self._bootstrapped(reward, alive, bootstrap)
        return target, None if behaviour is None else self._bootstrapped(reward, alive, behaviour)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.ndim != 2:
            raise ValueError(
                "MODIPLoss expects a [B, T] TensorDict of T consecutive steps, got batch_size "
                f"{tuple(tensordict.batch_size)}."
            )
        obs = read_key(self, tensordict, "observation")
        action = read_key(self, tensordict, "action")
        next_obs = read_key(self, tensordict, "observation", under="next")
        reward = read_key(self, tensordict, "reward", under="next")
        terminated = read_key(self, tensordict, "terminated", under="next")
        horizon = obs.shape[1]

        with (
            torch.no_grad(),
            self.target_world_model_params.to_module(self.world_model, preserve_module_state=False),
        ):
            next_z_target = self.world_model.encode(next_obs)  # hbar(s_{t+1}), [B, T, L]
        target, behaviour_target = self._td_target(reward, terminated, next_z_target)  # [B, T, 1]

        with self.world_model_params.to_module(self.world_model, preserve_module_state=False):
            wm = self.world_model
            z = wm.encode(obs)  # h(s_t), [B, T, L]
            zhat = [z[:, 0]]
            for t in range(horizon):
                zhat.append(wm.next(zhat[-1], action[:, t]))
            zhat = torch.stack(zhat, 1)  # zhat_0..zhat_T
            if wm.sparse_reward:
                reward_logits = wm.reward_logits(zhat[:, :-1], action)
                reward_err = F.binary_cross_entropy_with_logits(
                    reward_logits, reward / wm.reward_max, reduction="none"
                )
            else:
                reward_err = (wm.reward(zhat[:, :-1], action) - reward) ** 2
            term_err = None
            if wm.termination_head is not None:
                term_err = F.binary_cross_entropy_with_logits(
                    wm.termination_logits(zhat[:, 1:]), terminated.to(z.dtype), reduction="none"
                )

        weights = self._step_weights(horizon, z)
        # Eq. (7): consistency of the unrolled latents with the EMA-encoded next states
        consistency = (zhat[:, 1:] - next_z_target) ** 2
        loss_consistency = (consistency.mean((0, 2)) * weights).sum()
        # Eq. (8): reward prediction on the unrolled latents
        loss_reward = (reward_err.mean((0, 2)) * weights).sum()

        with self.critic_params.to_module(self.critic, preserve_module_state=False):
            q = self.critic.q(z, action)  # Q(h(s_t), a_t)
            z_sg = z.detach()
            value = self.critic.v(z_sg)  # [2, B, T, 1]
            advantage = self.critic.advantage(z_sg, action)
            behaviour_value = None
            if behaviour_target is not None:
                behaviour_value = self.critic.behaviour_value(z_sg)
        # Eq. (10): Q regression to the TD target
        loss_q = (((q - target) ** 2).mean((0, 2)) * weights).sum()
        # Eq. (15): mean over the two heads of Eq. (11)
        va = value_advantage_loss(
            value,
            advantage,
            q,
            target,
            self.rho,
            rho_means=self.rho_means,
            indicator_vs=self.indicator_vs,
        )
        loss_value = (va.mean((0, 1, 3)) * weights).sum()

        extra = {}
        if behaviour_value is not None:
            # TD(0) evaluation of the data's behaviour: a regression, where AFU's loss above
            # learns the best value the data's actions allow
            behaviour_err = (behaviour_value - behaviour_target) ** 2
            extra["loss_behaviour_value"] = (
                self.value_coef * (behaviour_err.mean((0, 2)) * weights).sum()
            )
        if term_err is not None:
            extra["loss_termination"] = (
                self.termination_coef * (term_err.mean((0, 2)) * weights).sum()
            )
        return TensorDict(
            {
                **extra,
                "loss_consistency": self.consistency_coef * loss_consistency,
                "loss_reward": self.reward_coef * loss_reward,
                "loss_q": self.value_coef * loss_q,
                "loss_value": self.value_coef * loss_value,
                "td_target": target.mean(),
                "q": q.detach().mean(),
                "value": value.detach().mean(),
                "advantage": advantage.detach().mean(),
            },
            batch_size=[],
        )
