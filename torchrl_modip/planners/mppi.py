"""DP-guided MPPI planner with a terminal state value (paper Sec. 4.2, Eq. (6), App. A).

The planner is a TorchRL :class:`~torchrl.modules.planners.MPCPlannerBase`, so it can be the
``policy`` of a ``Collector``, but its rollouts never touch a TensorDict or an env: every
candidate of every environment is one row of plain ``[B * N, ...]`` tensors pushed through the
world-model protocol (``encode``, ``next``, ``reward``, optionally fused ``next_and_reward``) and
the critic protocol (``value``, ``q``). TorchRL's own ``MPPIPlanner`` rolls out through
``env.rollout`` and spends most of its time in TensorDict machinery (see benchmarks/planner.py).

Warm start: the final mean of each plan is written to ``"planner_mean"`` ([..., H, A]) next to
the action. Append :meth:`DPGuidedMPPIPlanner.make_primer` to the env: the primer declares the
key, copies it from step to step and zeroes it whenever that env is reset (also for partial
resets inside a batched env), so each environment of a batched or multi-process collector
carries its own plan. The method is also exposed under TorchRL's primer protocol name
``make_tensordict_primer``, so ``Collector(..., auto_register_policy_transforms=True)`` wires it
(with an ``InitTracker``) by itself. Rows flagged ``"is_init"`` are zeroed as well. Without the
key, every call starts cold from a zero mean.
"""

from __future__ import annotations

import contextlib

import torch
from tensordict import NestedKey, TensorDictBase
from torch import Tensor, nn
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase, TensorDictPrimer
from torchrl.modules.planners import MPCPlannerBase

from torchrl_modip.keys import require_key
from torchrl_modip.modules import get_chunk_policy
from torchrl_modip.planners.fused import FusedLatentRollout

TERMINALS = ("value", "behaviour_value", "q", "none")
READOUTS = ("mean", "best", "sample")


class _PlanningSpecEnv(EnvBase):
    """Spec-only env handed to ``MPCPlannerBase``, which takes its keys and action spec from an env.

    The planner imagines in latent space through the world model, so this env is never stepped.
    """

    def __new__(cls, *args, **kwargs):
        return super().__new__(cls, *args, _batch_locked=False, **kwargs)

    def __init__(self, observation_key: NestedKey, obs_dim: int, action_spec: TensorSpec):
        super().__init__(device=action_spec.device)
        self.observation_spec = Composite({observation_key: Unbounded((obs_dim,))})
        self.action_spec = action_spec
        self.reward_spec = Unbounded((1,))

    def _step(self, tensordict):
        raise NotImplementedError("the planner rolls out in the world model, not in an env")

    _reset = _step

    def _set_seed(self, seed):
        return seed

    def __getstate__(self) -> dict:
        """The state without a collector's weak reference, which does not pickle.

        A ``Collector`` calls ``register_collector`` on its policy when the policy has one; the
        planner, a ``TensorDictModule``, forwards that lookup to this env (its ``module``), so
        the collector's weak reference lands here and would make the planner unpicklable (no
        ``torch.save``, no multi-process collector) once any collector has used it.
        """
        state = dict(super().__getstate__())
        state.pop("_collector", None)
        return state


def _leaf_action_spec(action_spec: TensorSpec, action_key: NestedKey) -> TensorSpec:
    """The per-env action spec: the leaf of a Composite, without batch dims of a batched env."""
    if isinstance(action_spec, Composite):
        action_spec = action_spec[action_key]
    while action_spec.ndim > 1:
        action_spec = action_spec[0]
    return action_spec.clone()


def _finite_std(returns: Tensor, finite: Tensor) -> Tensor:
    """``[B, 1]``: standard deviation of each row's finite returns (a floor keeps equal scores
    finite)."""
    count = finite.sum(1, keepdim=True).clamp_min(1)
    values = returns.masked_fill(~finite, 0.0)
    mean = values.sum(1, keepdim=True) / count
    var = ((values - mean).square() * finite).sum(1, keepdim=True) / count
    return var.sqrt().clamp_min(1e-6)


@contextlib.contextmanager
def _eval_mode(*objects):
    """Plan with dropout off (``eval()``), then give each module back its training flag."""
    training = [m for m in objects if isinstance(m, nn.Module) and m.training]
    for module in training:
        module.eval()
    try:
        yield
    finally:
        for module in training:
            module.train()


def _resolve_prior(prior):
    """Accept a chunk policy (anything with ``sample_chunks``) or an actor that wraps one."""
    if prior is None or hasattr(prior, "sample_chunks"):
        return prior
    return get_chunk_policy(prior)


class DPGuidedMPPIPlanner(MPCPlannerBase):
    """MPPI over latent rollouts, seeded with action chunks from a policy prior (MODIP, Eq. (6)).

    Per call and per environment: encode the observation; draw ``num_prior_samples`` sequences
    from the prior once (kept across iterations); start the Gaussian at the previous plan shifted
    by one step (zero at an episode start) with std ``max_std``; then for ``iterations`` rounds
    sample the remaining candidates from the Gaussian (clamped to the action bounds), score all of
    them with Eq. (6), keep the ``num_elites`` best and refit mean and std with weights
    ``softmax(temperature * G)`` (App. A). The first action of the ``readout`` sequence is
    executed; the final mean is the next step's warm start whatever the read-out.

    Args:
        world_model: offers ``encode(obs)``, ``next(z, a)``, ``reward(z, a)``; a fused
            ``next_and_reward(z, a) -> (z', r)`` is used when present, and a
            ``termination_head`` with ``terminates(z) -> bool [...]`` (see ``termination``).
            Any object works.
        critic: offers ``value(z) -> [..., 1]`` (terminal ``"value"``),
            ``behaviour_value(z)`` with ``has_behaviour_value`` (terminal
            ``"behaviour_value"``) and/or ``q(z, a)`` (terminal ``"q"``). Unused (may be
            ``None``) for terminal ``"none"``.
        action_spec: the env's action spec (a leaf, or a Composite holding ``action_key``; batch
            dims of a batched env are dropped). Bounded specs give the clamping bounds.

    Keyword Args:
        prior: the planner's proposal distribution (the paper's DP prior; "prior" names this
            role only): an actor (``modules.make_diffusion_actor``/``make_gaussian_actor``) or
            the chunk policy inside one, with ``sample_chunks(cond, n) -> [B, n, H_pi, A]``
            conditioned on ``prior_condition(z, obs)``; ``None``: pure MPPI.
            When ``horizon > H_pi`` a chunk is continued by sampling again at the latent the world
            model predicts after ``H_pi`` steps.
        prior_condition: builds the prior's condition from the latent and the observation, e.g.
            :class:`~torchrl_modip.modules.PolicyCondition`; ``None``: the latent. One that
            ``reads_observation`` can only be sampled at the real state, so it refuses
            ``horizon > H_pi`` and the ``"q"`` terminal (both sample at imagined latents).
        horizon, num_samples, num_prior_samples, num_elites, iterations: H, N, N_pi, K, I.
        temperature: inverse temperature tau of the elite weights (App. A; paper: 0.01, on raw
            returns; with ``score_norm`` on returns in units of their spread within the state,
            where TD-MPC2's 0.5 is a natural value).
        score_norm: divide each state's candidate returns by their standard deviation within
            that state before the temperature, so the elite weights do not depend on the
            task's return scale (with raw returns of ~400 spread by ~1, App. A's 0.01 weights
            the elites within 2 % of uniform on one task and one-hot on another).
        pessimism: ``None``: the critic's own terminal ``value(z)`` (the min of the two V
            heads for :class:`~torchrl_modip.modules.Critic`). A number ``k``: the terminal is
            ``mean(V1, V2) - k * |V1 - V2| / 2`` (``k = 1`` is the min, ``0`` the mean); needs a
            critic with both heads (``v(z) -> [2, ..., 1]`` and ``reduce_heads``, as
            :class:`~torchrl_modip.modules.Critic`).
        prior_fallback: ``None``: off. A number ``kappa``: act with the prior's first draw (an
            unranked DP sample, what the DP alone would do) wherever the top-scored candidate's
            margin over the state's median score is at most ``kappa`` times its uncertainty
            (``gamma^H |V1 - V2| / 2`` at its terminal latent): a ranking the critic's own heads
            do not agree on is not acted on. Needs a prior, terminal ``"value"`` and both heads.
        termination: when the world model has a termination head, an imagined rollout earns no
            reward and no terminal value after the first latent at which it predicts a
            termination (TD-MPC2's ``_estimate_value`` for episodic tasks); ``False`` ignores
            the head (the paper's Eq. (6)).
        min_std, max_std: clamp of the Gaussian std (TD-MPC2: 0.05, 2).
        gamma: discount of Eq. (6).
        terminal: ``"value"`` (V(z_H), Eq. (6)), ``"behaviour_value"`` (V_β(z_H), the value of
            the data's behaviour, which a DP cloned from it follows: ranking its draws by
            rewards plus V_β is one step of policy improvement over the DP), ``"q"``
            (Q(z_H, pi(z_H)) with the prior sampled at every candidate's terminal latent,
            Eq. (1)) or ``"none"``.
        readout: which sequence is executed. ``"mean"``: the final weighted mean of the elites
            (App. A). ``"best"``: the final iteration's highest-scoring candidate (Sec. 3: "the
            first action ... of the best sequence"). ``"sample"``: one elite drawn with its
            weight (TD-MPC2's code). The two last execute a candidate itself, which a
            multimodal prior's mean is not (docs/design.md, "Which plan the planner executes").
        policy_only: act with the first action of one prior chunk, without planning.
        exploration_std: std of Gaussian noise added to the executed action (data collection).
        observation_key, action_key, mean_key: TensorDict keys read and written (an input
            without ``observation_key`` raises a ``KeyError`` naming it and the keys present).
        amp_dtype: run networks under ``torch.autocast`` with this dtype (e.g. ``torch.bfloat16``
            on CPUs with AMX; the fused evaluator casts its weights instead); returns, means and
            stds stay float32. ``None``: full precision.
        compile: ``torch.compile`` the rollout (Eq. (6) without the ``"q"`` terminal's prior
            samples) and the prior's sampler (with eager's random stream: a seed gives the same
            plans compiled or not). Compiles per batch size and process (the rollout twice with
            a prior: the first iteration also imagines the prior's candidates; a pickled
            planner, e.g. in a multi-process collector's worker, compiles again): seconds to
            tens of seconds on CPU.
        fused: evaluate a :class:`~torchrl_modip.modules.LatentWorldModel` and
            :class:`~torchrl_modip.modules.Critic` with :class:`FusedLatentRollout` (the same
            functions in fewer, larger ops); other objects always go through the protocol.
            ``None`` (default): fused when compiling, the only case where it pays off.

    Attributes:
        fallback_count: number of (env, call) pairs for which, in some iteration, every candidate
            had a non-finite return; those envs act with the prior's first sequence (or the
            warm-start plan without a prior) instead.
        prior_fallback_count: number of (env, call) pairs that acted with the prior's first
            draw by ``prior_fallback``; ``plan_count``: (env, call) pairs planned.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_modip.modules import Critic, LatentWorldModel, make_diffusion_actor
        >>> from torchrl_modip.planners import DPGuidedMPPIPlanner
        >>> world_model, critic = LatentWorldModel(11, 3, mlp_dim=64), Critic(50, 3, mlp_dim=64)
        >>> prior = make_diffusion_actor(50, 3, chunk=4, hidden=64, in_key="latent")
        >>> planner = DPGuidedMPPIPlanner(
        ...     world_model, critic, Bounded(-1.0, 1.0, shape=(3,)), prior=prior,
        ...     num_samples=32, num_prior_samples=8, num_elites=4, iterations=2,
        ... )
        >>> td = planner(TensorDict(observation=torch.randn(2, 11), batch_size=[2]))
        >>> td["action"].shape, td["planner_mean"].shape  # first action; the warm start
        (torch.Size([2, 3]), torch.Size([2, 4, 3]))

        As a collector's policy, ``env.append_transform(planner.make_primer())`` carries the
        per-env warm start across steps (``examples/custom_loop.py``).
    """

    def __init__(
        self,
        world_model,
        critic,
        action_spec: TensorSpec,
        *,
        prior=None,
        prior_condition: nn.Module | None = None,
        horizon: int = 4,
        num_samples: int = 512,
        num_prior_samples: int = 24,
        num_elites: int = 64,
        iterations: int = 6,
        temperature: float = 0.01,
        score_norm: bool = False,
        pessimism: float | None = None,
        prior_fallback: float | None = None,
        termination: bool = True,
        min_std: float = 0.05,
        max_std: float = 2.0,
        gamma: float = 0.99,
        terminal: str = "value",
        readout: str = "mean",
        policy_only: bool = False,
        exploration_std: float = 0.0,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        mean_key: NestedKey = "planner_mean",
        amp_dtype: torch.dtype | None = None,
        compile: bool = False,
        fused: bool | None = None,
    ):
        prior = _resolve_prior(prior)
        if terminal not in TERMINALS:
            raise ValueError(f"terminal must be one of {TERMINALS}, got {terminal!r}")
        if readout not in READOUTS:
            raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
        if prior is None and (terminal == "q" or policy_only):
            raise ValueError("terminal='q' and policy_only=True need a prior")
        if terminal == "behaviour_value" and not getattr(critic, "has_behaviour_value", False):
            raise ValueError(
                "terminal='behaviour_value' reads a V_β head: build the critic with "
                "behaviour_value=True (config: model.behaviour_value=true)"
            )
        if prior is not None and getattr(prior_condition, "reads_observation", False):
            if terminal == "q" or horizon > prior.chunk:
                raise ValueError(
                    f"a prior conditioned on the observation is sampled only at the real state: "
                    f"it needs horizon <= its chunk ({prior.chunk}) and a terminal other than "
                    f"'q', got horizon={horizon}, terminal={terminal!r}"
                )
        needs_heads = pessimism is not None or prior_fallback is not None
        if needs_heads and (terminal != "value" or not hasattr(critic, "reduce_heads")):
            raise ValueError(
                "pessimism and prior_fallback read both V heads: they need terminal='value' and "
                f"a critic with v(z) and reduce_heads (a Critic), got terminal={terminal!r}, "
                f"{type(critic).__name__}"
            )
        if prior_fallback is not None and prior is None:
            raise ValueError("prior_fallback acts with a prior draw: it needs a prior")
        num_prior_samples = num_prior_samples if prior is not None else 0
        if not 0 <= num_prior_samples <= num_samples or not 0 < num_elites <= num_samples:
            raise ValueError(
                f"need 0 <= num_prior_samples <= num_samples and 0 < num_elites <= num_samples, "
                f"got {num_prior_samples}, {num_samples}, {num_elites}"
            )
        spec = _leaf_action_spec(action_spec, action_key)
        env = _PlanningSpecEnv(observation_key, getattr(world_model, "obs_dim", -1), spec)
        super().__init__(env, action_key=action_key)
        self.world_model, self.critic, self.prior = world_model, critic, prior
        self.prior_condition = prior_condition
        self.observation_key, self.mean_key = observation_key, mean_key
        self.horizon, self.num_samples, self.num_elites = horizon, num_samples, num_elites
        self.num_prior_samples, self.iterations = num_prior_samples, iterations
        self.temperature, self.gamma = temperature, gamma
        self.score_norm, self.pessimism, self.prior_fallback = score_norm, pessimism, prior_fallback
        self._needs_heads = needs_heads
        self.termination = termination
        has_head = getattr(world_model, "termination_head", None) is not None
        self._terminates = world_model.terminates if termination and has_head else None
        self.min_std, self.max_std = min_std, max_std
        self.terminal, self.readout, self.policy_only = terminal, readout, policy_only
        self.exploration_std, self.amp_dtype = exploration_std, amp_dtype
        self.action_dim = spec.shape[-1]
        bounded = hasattr(spec, "space") and hasattr(spec.space, "low")
        self.register_buffer("low", spec.space.low.float() if bounded else None)
        self.register_buffer("high", spec.space.high.float() if bounded else None)
        for name in ("fallback_count", "prior_fallback_count", "plan_count"):
            self.register_buffer(name, torch.zeros((), dtype=torch.long), persistent=False)
        self.out_keys = [action_key, mean_key]
        self.spec = Composite(
            {action_key: spec, mean_key: Unbounded((horizon, self.action_dim), dtype=spec.dtype)}
        )
        self._next_and_reward = getattr(world_model, "next_and_reward", None)
        self._fused = None
        if compile if fused is None else fused:  # default: fused exactly when compiling
            self._fused = FusedLatentRollout.maybe(
                world_model,
                critic,
                dtype=amp_dtype or torch.float32,
                compile=compile,
                termination=termination,
            )
        self._compile = compile
        self._bind_evaluators()
        self._buffers_key, self._actions, self._noise = None, None, None

    def _bind_evaluators(self) -> None:
        """The rollout and terminal-value functions (fused, compiled protocol, or protocol) and
        the prior's sampler (compiled with ``compile=True``).

        Compiled units stay small (one imagined step, or one protocol rollout): compiling the
        whole scoring (H steps and the value) as one graph was measured no faster, its many
        live activation buffers being allocated afresh on every call.
        """
        self._sample_chunks = None if self.prior is None else self.prior.sample_chunks
        if self._compile and self.prior is not None:
            # Eager's random-number stream: a seed gives the same proposals compiled or not.
            self._sample_chunks = torch.compile(
                self._sample_chunks, dynamic=False, options={"fallback_random": True}
            )
        value = "behaviour_value" if self.terminal == "behaviour_value" else "value"
        if self._fused is not None:
            self._rollout, self._heads = self._fused.rollout, self._fused.head_values
            self._value = self._fused.value if value == "value" else self.critic.behaviour_value
            return
        self._rollout, self._value = self._protocol_rollout, getattr(self.critic, value, None)
        self._heads = getattr(self.critic, "v", None)
        if self._compile:
            self._rollout = torch.compile(self._rollout, dynamic=False)
            self._value = self._value and torch.compile(self._value, dynamic=False)
            self._heads = self._heads and torch.compile(self._heads, dynamic=False)

    def __getstate__(self) -> dict:  # compiled functions do not pickle: rebuilt on load
        state = dict(super().__getstate__())
        for key in ("_rollout", "_value", "_heads", "_sample_chunks"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self._bind_evaluators()

    # ---------------------------------------------------------------- TorchRL face
    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer that carries ``mean_key`` between steps and zeroes it when an env resets.

        TorchRL's name for it: ``get_env_transforms_from_module(planner)`` and
        ``Collector(..., auto_register_policy_transforms=True)`` find and append it.
        """
        mean_spec = self.spec[self.mean_key]
        return TensorDictPrimer({self.mean_key: mean_spec.clone()}, expand_specs=True)

    make_primer = make_tensordict_primer

    def planning(self, tensordict: TensorDictBase) -> Tensor:
        """``MPCPlannerBase`` API: the action only (``forward`` also writes the plan)."""
        return self._plan_tensordict(tensordict)[0]

    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs) -> TensorDictBase:
        # Set directly: TensorDictModule's writer passes each tensor through
        # TensorDict.from_any, which looks pandas up on every call (and imports it once).
        out = tensordict if tensordict_out is None else tensordict_out
        for key, value in zip(self.out_keys, self._plan_tensordict(tensordict)):
            out.set(key, value)
        return out

    def _plan_tensordict(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        batch, horizon, adim = tensordict.batch_size, self.horizon, self.action_dim
        # the warm start and "is_init" are optional: without them, a cold start
        obs = require_key(
            tensordict,
            self.observation_key,
            f"{type(self).__name__} reads the observation",
            "Build the planner with observation_key=<key>.",
        )
        prev_mean = tensordict.get(self.mean_key, None)
        is_init = tensordict.get("is_init", None)
        action, mean = self.plan(
            obs.reshape(-1, obs.shape[-1]),
            None if prev_mean is None else prev_mean.reshape(-1, horizon, adim),
            None if is_init is None else is_init.reshape(-1),
        )
        return action.reshape(*batch, adim), mean.reshape(*batch, horizon, adim)

    # ---------------------------------------------------------------- plain-tensor planner
    @torch.no_grad()
    def plan(
        self, obs: Tensor, prev_mean: Tensor | None = None, is_init: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Plan for a batch of observations ``[B, O]``.

        ``prev_mean`` ``[B, H, A]`` is the previous plan of each env (``None``: cold start) and
        ``is_init`` ``[B]`` flags episode starts. Returns the action ``[B, A]`` and this step's
        plan ``[B, H, A]`` (pass it back as ``prev_mean`` at the next step).
        """
        with self._networks_planning(obs.device):
            z = self.world_model.encode(obs)
            cond = None if self.prior is None else self._prior_cond(z, obs)
            if self.policy_only:
                mean = executed = self._prior_sequences(z, cond, 1)[:, :, 0]
            else:
                executed, mean = self._mppi(z, cond, self._warm_start(prev_mean, is_init, z))
        mean = self._clamp(mean.float())  # a weighted mean can round past a bound
        action = self._clamp(executed[0].float())
        if self.exploration_std > 0:
            action = self._clamp(action + self.exploration_std * torch.randn_like(action))
        return action, mean.transpose(0, 1)

    def _warm_start(self, prev_mean: Tensor | None, is_init: Tensor | None, z: Tensor) -> Tensor:
        """Previous plan shifted by one step, time-major ``[H, B, A]``; zero at episode starts."""
        mean = z.new_zeros(self.horizon, z.shape[0], self.action_dim, dtype=torch.float32)
        if prev_mean is not None:
            mean[:-1] = prev_mean.transpose(0, 1)[1:]
            if is_init is not None:
                mean.masked_fill_(is_init.view(1, -1, 1), 0.0)
        return mean

    def _mppi(self, z: Tensor, cond: Tensor | None, mean: Tensor) -> tuple[Tensor, Tensor]:
        """The sequence to execute and the final mean, both time-major ``[H, B, A]``."""
        horizon, batch, adim = self.horizon, z.shape[0], self.action_dim
        n, n_prior, k = self.num_samples, self.num_prior_samples, self.num_elites
        actions, noise = self._candidate_buffers(batch, z.device)
        scores = z.new_empty(batch, n, dtype=torch.float32)  # Eq. (6) without a "q" terminal
        z_end = z.new_empty(batch, n, z.shape[-1])  # z_H per candidate, for a "q" terminal
        spread = z.new_zeros(batch, n, dtype=torch.float32)  # gamma^H |V1 - V2| / 2
        alive = z.new_ones(batch, n, dtype=torch.float32)  # no termination predicted before z_H
        if n_prior:
            actions[:, :, :n_prior] = self._prior_sequences(z, cond, n_prior)
        warm_start, std = mean, torch.full_like(mean, self.max_std)
        failed = torch.zeros(batch, dtype=torch.bool, device=z.device)
        elites = weights = None  # iterations=0 executes the warm start
        for i in range(self.iterations):
            if n > n_prior:
                torch.randn(noise.shape, out=noise, device=noise.device)
                noise.mul_(std.unsqueeze(2)).add_(mean.unsqueeze(2))
                actions[:, :, n_prior:] = self._clamp(noise)
            # The prior's sequences are drawn once per call and the model is deterministic:
            # they are imagined with the first iteration's candidates, in the same batch, and
            # not again (a "q" terminal, which samples the prior, is still drawn afresh in
            # every iteration, as for all candidates).
            new = slice(0 if i == 0 else n_prior, n)
            if new.start < n:
                self._imagine_into(
                    scores[:, new],
                    z_end[:, new],
                    spread[:, new],
                    alive[:, new],
                    z,
                    actions[:, :, new],
                )
            returns = self._add_q_terminal(scores, z_end, alive)
            finite = returns.isfinite()
            failed |= ~finite.any(dim=1)
            returns = returns.masked_fill(~finite, -torch.inf)  # non-finite: worst score
            elite_returns, idx = returns.topk(k, dim=1)
            elites = actions.gather(2, idx.view(1, batch, k, 1).expand(horizon, batch, k, adim))
            # App. A: w = softmax(tau * (G - G_max)) over the elites (softmax subtracts the max);
            # a row without any finite return gets uniform weights (and falls back below).
            logits = elite_returns
            if self.score_norm:
                logits = logits / _finite_std(returns, finite)
            weights = torch.softmax(self.temperature * logits, dim=1).nan_to_num_(1.0 / k)
            weights = weights.view(1, batch, k, 1)
            mean = (weights * elites).sum(dim=2)
            var = (weights * (elites - mean.unsqueeze(2)).square()).sum(dim=2)
            std = var.sqrt().clamp_(self.min_std, self.max_std)
        self.fallback_count += failed.sum()
        self.plan_count += batch
        fallback = actions[:, :, 0] if n_prior else warm_start
        executed = self._read_out(elites, weights, mean)
        if self.prior_fallback is not None and elites is not None:
            unsure = self._unsure(returns, finite, spread) & ~failed
            self.prior_fallback_count += unsure.sum()
            failed = failed | unsure
        failed = failed.view(1, batch, 1)
        return torch.where(failed, fallback, executed), torch.where(failed, fallback, mean)

    def _unsure(self, returns: Tensor, finite: Tensor, spread: Tensor) -> Tensor:
        """``[B]``: the top candidate's margin over the median is within ``prior_fallback``
        times its value heads' disagreement."""
        best, idx = returns.max(dim=1)
        median = returns.masked_fill(~finite, torch.nan).nanmedian(dim=1).values
        return best - median <= self.prior_fallback * spread.gather(1, idx[:, None])[:, 0]

    def _read_out(self, elites: Tensor | None, weights: Tensor | None, mean: Tensor) -> Tensor:
        """The executed sequence ``[H, B, A]`` from the final elites ``[H, B, K, A]`` (sorted
        best first) and their weights ``[1, B, K, 1]``."""
        if self.readout == "mean" or elites is None:
            return mean
        if self.readout == "best":
            return elites[:, :, 0]
        horizon, batch, k, adim = elites.shape
        idx = torch.multinomial(weights.view(batch, k), 1)  # [B, 1]
        return elites.gather(2, idx.view(1, batch, 1, 1).expand(horizon, batch, 1, adim))[:, :, 0]

    def _imagine_into(
        self,
        scores: Tensor,
        z_end: Tensor,
        spread: Tensor,
        alive: Tensor,
        z: Tensor,
        actions: Tensor,
    ) -> None:
        """Imagine candidates ``actions [H, B, n, A]`` from latents ``z [B, L]``; write their
        scores without a "q" terminal to ``scores [B, n]``, their ``z_H`` to ``z_end``, their
        terminal heads' disagreement to ``spread`` (when the planner reads both heads) and
        whether no termination was predicted to ``alive`` (with a termination head)."""
        horizon, batch, n, adim = actions.shape
        rows = z.repeat_interleave(n, dim=0)  # candidate rows [B * n, L]
        ret, z_h, half_range, live = self._imagine_with_spread(
            rows, actions.reshape(horizon, batch * n, adim)
        )
        scores.copy_(ret.view(batch, n))
        z_end.copy_(z_h.view(batch, n, -1))
        if half_range is not None:
            spread.copy_(half_range.view(batch, n))
        if live is not None:
            alive.copy_(live.view(batch, n))

    @torch.no_grad()
    def score(self, obs: Tensor, candidates: Tensor) -> Tensor:
        """Eq. (6) scores ``[B, n]`` of given action sequences ``candidates [B, n, H, A]`` at
        observations ``[B, O]``, with this planner's terminal, networks and precision: what the
        planner ranks its candidates by (``diagnose_planner`` compares them with true returns).
        """
        batch, n, horizon, adim = candidates.shape
        with self._networks_planning(obs.device):
            z = self.world_model.encode(obs).repeat_interleave(n, dim=0)
            actions = candidates.reshape(batch * n, horizon, adim).transpose(0, 1)
            return self.score_latents(z, actions).view(batch, n).float()

    def score_latents(self, z: Tensor, actions: Tensor) -> Tensor:
        """Scores of candidates ``actions [H, R, A]`` from latents ``z [R, L]``: ``[R]``."""
        return self._add_q_terminal(*self._imagine(z, actions))

    def _add_q_terminal(self, ret: Tensor, z: Tensor, alive: Tensor | None) -> Tensor:
        if self.terminal != "q":
            return ret
        # Eq. (1): Q(z_H, pi(z_H)) with the prior sampled at every candidate's terminal latent
        # (outside the compiled rollout: the prior draws random numbers).
        z = z.reshape(-1, z.shape[-1])  # the chunk-policy protocol takes [rows, D]
        action = self._clamp(self._sample_chunks(self._prior_cond(z), 1)[:, 0, 0])
        q = self.critic.q(z, action).view(ret.shape).float()
        return ret + self.gamma**self.horizon * (q if alive is None else alive * q)

    def _imagine(self, z: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """The deterministic part of the scores ``[R]`` (with the V terminal), ``z_H`` and
        ``[R]`` 1 where no termination was predicted (``None`` without a termination head)."""
        ret, z, _, alive = self._imagine_with_spread(z, actions)
        return ret, z, alive

    def _imagine_with_spread(
        self, z: Tensor, actions: Tensor
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """:meth:`_imagine`'s ``ret`` and ``z_H``, ``gamma^H |V1 - V2| / 2`` at ``z_H`` ``[R]``
        (``None`` unless ``pessimism`` or ``prior_fallback`` reads both heads), and ``alive``."""
        rewards, z, alive = self._rollout(z, actions)  # [H, R] float32, z_H, [R] or None
        discounts = self.gamma ** torch.arange(len(rewards), device=rewards.device)
        # Eq. (6): sum_k gamma^k R(z_{t+k}, a_{t+k}) + gamma^H V(z_{t+H})
        ret, half_range = (discounts.unsqueeze(1) * rewards).sum(0), None
        if self.terminal in ("value", "behaviour_value"):
            end = self.gamma**self.horizon if alive is None else self.gamma**self.horizon * alive
            if self._needs_heads:
                heads = self._heads(z).squeeze(-1).float()  # [2, R]
                half_range = (heads[0] - heads[1]).abs() / 2
                if self.pessimism is None:  # the critic's own terminal, from the heads at hand
                    value = self.critic.reduce_heads(heads)
                else:
                    value = heads.mean(0) - self.pessimism * half_range
                half_range = end * half_range
            else:
                value = self._value(z).squeeze(-1).float()
            ret = ret + end * value
        return ret, z, half_range, alive

    def _protocol_rollout(self, z: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """Per-step rewards ``[H, R]``, the final latent and, with a termination head, ``[R]``
        1 where no termination was predicted (rewards after one are 0), through the protocol."""
        rewards, alive = [], None if self._terminates is None else z.new_ones(z.shape[0])
        for a in actions:
            z, reward = self._step(z, a)
            reward = reward.squeeze(-1).float()
            if alive is not None:
                reward = reward * alive
                alive = alive * ~self._terminates(z)
            rewards.append(reward)
        return torch.stack(rewards), z, alive

    def _step(self, z: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        if self._next_and_reward is not None:
            return self._next_and_reward(z, a)
        return self.world_model.next(z, a), self.world_model.reward(z, a)

    def _prior_cond(self, z: Tensor, obs: Tensor | None = None) -> Tensor:
        """The prior's condition at latents ``z`` (``obs``: only at the real state)."""
        return z if self.prior_condition is None else self.prior_condition(z, obs)

    def _prior_sequences(self, z: Tensor, cond: Tensor, n: int) -> Tensor:
        """``n`` prior sequences of length H per state, time-major ``[H, B, n, A]``, the first
        chunk sampled at the root condition ``cond``.

        A chunk shorter than H is continued from the latent reached after executing it.
        """
        batch, adim = z.shape[0], self.action_dim
        chunk = self._clamp(self._sample_chunks(cond, n).float())  # [B, n, H_pi, A]
        pieces, length = [chunk], chunk.shape[2]
        z = z.repeat_interleave(n, dim=0)
        while length < self.horizon:
            for a in pieces[-1].reshape(batch * n, -1, adim).unbind(1):
                z = self.world_model.next(z, a)
            chunk = self._clamp(self._sample_chunks(self._prior_cond(z), 1)[:, 0].float())
            pieces.append(chunk.view(batch, n, -1, adim))
            length += chunk.shape[1]
        return torch.cat(pieces, dim=2)[:, :, : self.horizon].permute(2, 0, 1, 3)

    # ---------------------------------------------------------------- helpers
    @contextlib.contextmanager
    def _networks_planning(self, device: torch.device):
        """The networks in eval mode (dropout off), under ``amp_dtype`` autocast when set."""
        amp = self.amp_dtype
        with _eval_mode(self.world_model, self.critic, self.prior):
            with torch.autocast(device.type, amp, enabled=amp is not None):
                yield

    def _clamp(self, actions: Tensor) -> Tensor:
        if self.low is None:
            return actions
        return torch.maximum(torch.minimum(actions, self.high), self.low)

    def _candidate_buffers(self, batch: int, device: torch.device) -> tuple[Tensor, Tensor]:
        """Preallocated ``[H, B, N, A]`` candidates and ``[H, B, N - N_pi, A]`` noise."""
        key = (batch, device)
        if self._buffers_key != key:
            shape = (self.horizon, batch, self.num_samples, self.action_dim)
            self._actions = torch.empty(shape, device=device)
            noise_shape = (*shape[:2], self.num_samples - self.num_prior_samples, shape[3])
            self._noise = torch.empty(noise_shape, device=device)
            self._buffers_key = key
        return self._actions, self._noise
