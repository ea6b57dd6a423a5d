"""DPGuidedMPPIPlanner: known-answer LQR, prior, specs, warm start, NaN fallback, Collector."""

from __future__ import annotations

import functools
import io
import pickle

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Bounded
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.weight_update import MultiProcessWeightSyncScheme

from torchrl_modip.envs import make_env
from torchrl_modip.modules import (
    Critic,
    DiffusionChunkPolicy,
    GaussianChunkPolicy,
    LatentWorldModel,
    make_diffusion_actor,
    make_gaussian_actor,
)
from torchrl_modip.planners import DPGuidedMPPIPlanner
from torchrl_modip.planners.fused import FusedLatentRollout
from torchrl_modip.planners.mppi import READOUTS, TERMINALS

GAMMA = 0.99


# ------------------------------------------------------------------ a problem with a known answer
def _lqr():
    """Two decoupled double integrators (dt = 0.1), r = -(x'Qx + u'Ru), discounted Riccati."""
    dt = 0.1
    a = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1.0]])
    b = np.array([[0, 0], [dt, 0], [0, 0], [0, dt]])
    q, r = np.eye(4), 0.1 * np.eye(2)
    p = q.copy()
    for _ in range(3000):  # discounted Riccati recursion to its fixed point
        k = GAMMA * np.linalg.solve(r + GAMMA * b.T @ p @ b, b.T @ p @ a)
        p = q + GAMMA * a.T @ p @ a - GAMMA * a.T @ p @ b @ k
    return {
        n: torch.tensor(m, dtype=torch.float32)
        for n, m in dict(a=a, b=b, q=q, r=r, p=p, k=k).items()
    }


LQR = _lqr()


def _quadratic(x, m):
    return ((x @ m) * x).sum(-1, keepdim=True)


class LQRModel:
    """True dynamics and reward as a world model; a plain object, not one of our modules."""

    obs_dim, action_dim = 4, 2

    def encode(self, obs):
        return obs

    def next(self, z, a):
        return z @ LQR["a"].T + a @ LQR["b"].T

    def reward(self, z, a):
        return -_quadratic(z, LQR["q"]) - _quadratic(a, LQR["r"])


class LQRCritic:
    """Exact cost-to-go V(x) = -x'Px and Q(x, u) = r(x, u) + gamma V(Ax + Bu)."""

    def value(self, z):
        return -_quadratic(z, LQR["p"])

    def q(self, z, a):
        return LQRModel().reward(z, a) + GAMMA * self.value(LQRModel().next(z, a))


class LQRPrior:
    """Chunk policy proposing the optimal open-loop sequence u = -Kx (plus optional noise)."""

    action_dim, cond_dim = 2, 4

    def __init__(self, chunk=4, noise=0.0):
        self.chunk, self.noise = chunk, noise

    def sample_chunks(self, cond, num_samples, *, generator=None):
        x = cond.repeat_interleave(num_samples, 0)
        chunk = []
        for _ in range(self.chunk):
            u = -x @ LQR["k"].T
            chunk.append(u)
            x = LQRModel().next(x, u)
        chunk = torch.stack(chunk, 1)
        chunk = chunk + self.noise * torch.randn(chunk.shape, generator=generator)
        return chunk.view(cond.shape[0], num_samples, self.chunk, 2)


SPEC = Bounded(-1.0, 1.0, shape=(2,))
X0 = torch.tensor([[0.3, 0.0, -0.3, 0.2]])  # the LQR controller stays inside the bounds from here


def _closed_loop(act, steps=40):
    x, mean, ret = X0.clone(), None, 0.0
    for t in range(steps):
        u, mean = act(x, mean)
        ret += GAMMA**t * LQRModel().reward(x, u).item()
        x = LQRModel().next(x, u)
    return ret


def _lqr_return():
    return _closed_loop(lambda x, m: (-x @ LQR["k"].T, None))


def _planner(prior=None, **kwargs):
    kwargs = {"num_samples": 128, "num_elites": 16, **kwargs}
    return DPGuidedMPPIPlanner(LQRModel(), LQRCritic(), SPEC, prior=prior, **kwargs)


@pytest.mark.parametrize(
    "prior,kwargs",
    [
        (None, {}),  # pure Gaussian MPPI
        (None, {"amp_dtype": torch.bfloat16}),  # reduced precision finds the same optimum
        (LQRPrior(noise=0.3), {"num_prior_samples": 16}),  # a mediocre prior
        (LQRPrior(chunk=2, noise=0.3), {"num_prior_samples": 16}),  # H > H_pi: chunk continued
        (LQRPrior(noise=0.3), {"num_prior_samples": 16, "terminal": "q"}),
    ],
)
def test_lqr_closed_loop_matches_riccati(prior, kwargs):
    torch.manual_seed(0)
    assert (-X0 @ LQR["k"].T).abs().max() < 1  # unconstrained optimum is feasible
    best = _lqr_return()
    planned = _closed_loop(_planner(prior, **kwargs).plan)
    assert planned <= best + 1e-4  # nothing beats the optimum
    assert planned == pytest.approx(best, rel=0.02)


def test_prior_matters_with_few_samples():
    """A prior proposing the optimum is found with 8 candidates; without it MPPI stays far off."""
    best = _lqr_return()
    kwargs = dict(num_samples=8, num_elites=2, iterations=2, temperature=10.0)
    torch.manual_seed(0)
    with_prior = _closed_loop(_planner(LQRPrior(), num_prior_samples=1, **kwargs).plan)
    torch.manual_seed(0)
    without = _closed_loop(_planner(None, **kwargs).plan)
    assert best - with_prior < 0.005 * abs(best)
    assert best - without > 10 * (best - with_prior)


def test_terminal_value_matters():
    """With H = 1 the exact terminal value gives the LQR action; no terminal gives u = 0."""
    x = X0.clone()
    with_value = _planner(horizon=1, num_samples=256, min_std=0.01).plan(x)[0]
    torch.testing.assert_close(with_value, -x @ LQR["k"].T, atol=0.05, rtol=0)
    no_terminal = _planner(horizon=1, terminal="none", min_std=0.01).plan(x)[0]
    assert no_terminal.abs().max() < 0.05


@pytest.mark.parametrize("chunk", [1, 3, 4, 6])
def test_policy_only_acts_with_prior_and_continues_short_chunks(chunk):
    """H = 4 from chunks of 1 or 3: each new chunk starts at the latent the last one reached."""
    planner = _planner(LQRPrior(chunk=chunk), policy_only=True)
    action, plan = planner.plan(X0)
    torch.testing.assert_close(action, -X0 @ LQR["k"].T)
    torch.testing.assert_close(plan, LQRPrior(chunk=4).sample_chunks(X0, 1)[:, 0])


# ------------------------------------------------------------------ read-outs
class FirstActionModel(LQRModel):
    """Reward a[0]: a candidate's score is known from its actions."""

    def reward(self, z, a):
        return a[:, :1]


class FixedPrior:
    """Proposes the same ``[n, H, A]`` candidates at every condition."""

    action_dim, cond_dim, chunk = 2, 4, 4

    def __init__(self, candidates):
        self.candidates = candidates

    def sample_chunks(self, cond, num_samples, *, generator=None):
        return self.candidates.expand(cond.shape[0], *self.candidates.shape).clone()


def _readout_planner(candidates, readout, temperature=1.0):
    n = len(candidates)
    return DPGuidedMPPIPlanner(
        FirstActionModel(),
        None,
        SPEC,
        prior=FixedPrior(candidates),
        num_samples=n,
        num_prior_samples=n,
        num_elites=n,
        iterations=1,
        terminal="none",
        readout=readout,
        temperature=temperature,
    )


def test_readouts_execute_the_mean_the_best_or_a_weighted_draw():
    """Two modes of equal score: ``mean`` executes their average, a sequence no candidate is;
    ``best`` and ``sample`` execute a candidate itself; the warm start is the mean for all."""
    modes = torch.tensor([[0.5, 1.0], [0.5, -1.0]]).view(2, 1, 2).expand(2, 4, 2)
    plans = {}
    for readout in READOUTS:
        torch.manual_seed(0)
        action, plans[readout] = _readout_planner(modes, readout).plan(X0.repeat(64, 1))
        torch.testing.assert_close(plans[readout], torch.tensor([0.5, 0.0]).expand(64, 4, 2))
        if readout == "mean":
            torch.testing.assert_close(action, torch.tensor([0.5, 0.0]).expand(64, 2))
        else:
            assert (action[:, 1].abs() == 1).all()
    # candidates with distinct scores: "best" executes the top one, "sample" draws by weight
    values = torch.tensor([-0.5, 0.0, 0.5, 1.0])
    candidates = values.view(4, 1, 1).expand(4, 4, 2)
    score = values * sum(GAMMA**k for k in range(4))
    best, _ = _readout_planner(candidates, "best").plan(X0.repeat(8, 1))
    assert (best == 1.0).all()
    torch.manual_seed(0)
    drawn, _ = _readout_planner(candidates, "sample").plan(X0.repeat(20000, 1))
    freq = (drawn[:, :1] == values).float().mean(0)
    torch.testing.assert_close(freq, torch.softmax(score, 0), atol=0.015, rtol=0)


class ScaledFirstActionModel(FirstActionModel):
    """Reward ``scale * a[0]``: the same ranking at another return scale."""

    def __init__(self, scale):
        self.scale = scale

    def reward(self, z, a):
        return self.scale * a[:, :1]


class DisagreeingCritic:
    """Two V heads, 0 and ``gap`` everywhere: their half-range is ``gap / 2``."""

    def __init__(self, gap):
        self.gap = gap

    def v(self, z):
        zero = z.new_zeros(z.shape[0], 1)
        return torch.stack([zero, zero + self.gap])

    def reduce_heads(self, v):
        return v.min(0).values

    def value(self, z):
        return self.reduce_heads(self.v(z))


_VALUES = torch.tensor([-0.5, 0.0, 0.5, 1.0])  # candidates' constant first action dimension


def _selection_planner(model=None, critic=None, **kwargs):
    candidates = _VALUES.view(4, 1, 1).expand(4, 4, 2)
    settings = dict(num_samples=4, num_prior_samples=4, num_elites=4, iterations=1)
    return DPGuidedMPPIPlanner(
        model or FirstActionModel(),
        critic or DisagreeingCritic(0.0),
        SPEC,
        prior=FixedPrior(candidates),
        **{**settings, **kwargs},
    )


def test_score_norm_makes_the_weights_independent_of_the_return_scale():
    """Rewards x1 and x100 rank alike: with ``score_norm`` the elites are drawn with the same
    weights (the same actions from one seed); App. A's raw-return softmax turns one-hot."""
    actions = {}
    for norm in (False, True):
        for scale in (1.0, 100.0):
            planner = _selection_planner(
                ScaledFirstActionModel(scale), readout="sample", temperature=1.0, score_norm=norm
            )
            torch.manual_seed(0)
            actions[norm, scale] = planner.plan(X0.repeat(4000, 1))[0][:, 0]
    torch.testing.assert_close(actions[True, 1.0], actions[True, 100.0])
    assert (actions[False, 100.0] == 1.0).all()  # raw returns x100: always the best
    assert (actions[False, 1.0] != 1.0).float().mean() > 0.05
    # the weights are softmax(tau * G / std(G)) within the state
    score = _VALUES * sum(GAMMA**k for k in range(4))
    freq = (actions[True, 1.0].unsqueeze(1) == _VALUES).float().mean(0)
    expected = torch.softmax(score / score.std(unbiased=False), 0)
    torch.testing.assert_close(freq, expected, atol=0.03, rtol=0)


def test_pessimism_subtracts_the_value_heads_disagreement():
    """``pessimism=k``: terminal mean(V) - k |V1 - V2| / 2; ``k=1`` is the Critic's min."""
    candidates = _VALUES.view(1, 4, 1, 1).expand(3, 4, 4, 2)
    obs = X0.repeat(3, 1)
    scores = {
        k: _selection_planner(critic=DisagreeingCritic(2.0), pessimism=k).score(obs, candidates)
        for k in (0.0, 1.0, 3.0)
    }
    end = GAMMA**4
    torch.testing.assert_close(scores[0.0] - scores[1.0], torch.full((3, 4), end * 1.0))
    torch.testing.assert_close(scores[1.0] - scores[3.0], torch.full((3, 4), end * 2.0))
    default, pessimistic = _small_modip_planner(), _small_modip_planner(pessimism=1.0)
    generator = torch.Generator().manual_seed(1)
    obs = torch.randn(5, 17, generator=generator)
    seqs = torch.rand(5, 3, 4, 6, generator=generator) * 2 - 1
    torch.testing.assert_close(pessimistic.score(obs, seqs), default.score(obs, seqs))


@pytest.mark.parametrize("gap, falls_back", [(1.0, False), (10.0, True)])
def test_prior_fallback_acts_with_the_prior_when_the_heads_disagree(gap, falls_back):
    """The top candidate (1.0) beats the median (0.25) by 0.75 * sum(gamma^k) ~ 2.96: a head
    disagreement of gamma^4 * gap / 2 above it (gap 10) hands the step to the prior's first
    draw (-0.5); below it (gap 1) the best is executed."""
    planner = _selection_planner(critic=DisagreeingCritic(gap), readout="best", prior_fallback=1.0)
    action, plan = planner.plan(X0.repeat(6, 1))
    expected = -0.5 if falls_back else 1.0
    assert (action == expected).all()
    assert int(planner.prior_fallback_count) == (6 if falls_back else 0)
    assert int(planner.plan_count) == 6
    if falls_back:  # the warm start follows the executed prior draw
        assert (plan == -0.5).all()


def test_selection_settings_refuse_what_they_cannot_read():
    with pytest.raises(ValueError, match="both V heads"):
        _selection_planner(critic=LQRCritic(), pessimism=1.0)
    with pytest.raises(ValueError, match="both V heads"):
        _selection_planner(terminal="none", prior_fallback=1.0)
    with pytest.raises(ValueError, match="needs a prior"):
        DPGuidedMPPIPlanner(LQRModel(), DisagreeingCritic(1.0), SPEC, prior_fallback=1.0)


# ------------------------------------------------------------------ TensorDict face and specs
class PushModel(LQRModel):
    """Reward grows with |a|: the unconstrained optimum lies outside the bounds."""

    def reward(self, z, a):
        return 10 * a.abs().sum(-1, keepdim=True)


@pytest.mark.parametrize("batch", [(), (3,), (2, 3)])
def test_shapes_and_actions_inside_spec(batch):
    spec = Bounded(torch.tensor([-0.5, -1.0]), torch.tensor([1.0, 0.2]), shape=(2,))
    planner = DPGuidedMPPIPlanner(
        PushModel(),
        LQRCritic(),
        spec,
        prior=LQRPrior(noise=2.0),
        num_samples=64,
        num_prior_samples=8,
        num_elites=8,
        iterations=3,
        exploration_std=0.5,
    )
    torch.manual_seed(0)
    td = TensorDict({"observation": torch.randn(*batch, 4)}, batch)
    out = planner(td)
    assert out["action"].shape == (*batch, 2)
    assert out["planner_mean"].shape == (*batch, planner.horizon, 2)
    assert spec.is_in(out["action"])
    low, high = spec.space.low, spec.space.high
    assert ((out["planner_mean"] >= low) & (out["planner_mean"] <= high)).all()


def test_repeatable_under_seed():
    planner = _planner(LQRPrior(noise=0.3), num_prior_samples=8)
    obs = torch.randn(5, 4)
    torch.manual_seed(3)
    first = planner.plan(obs)
    torch.manual_seed(3)
    second = planner.plan(obs)
    third = planner.plan(obs)
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    assert not torch.equal(first[0], third[0])


def test_warm_start_shifts_and_resets_per_env():
    planner = _planner(iterations=0)  # no refinement: the plan is the warm start itself
    prev = torch.arange(3 * 4 * 2, dtype=torch.float32).view(3, 4, 2) / 24
    is_init = torch.tensor([False, True, False])
    action, plan = planner.plan(torch.zeros(3, 4), prev, is_init)
    expected = torch.cat([prev[:, 1:], torch.zeros(3, 1, 2)], 1)
    expected[1] = 0
    torch.testing.assert_close(plan, expected)
    torch.testing.assert_close(action, expected[:, 0])
    # TensorDict face: the mean is read from and written to "planner_mean"
    td = TensorDict(
        {"observation": torch.zeros(3, 4), "planner_mean": prev, "is_init": is_init[:, None]}, [3]
    )
    torch.testing.assert_close(planner(td)["planner_mean"], expected)


def test_primer_resets_mean_of_the_reset_env_only():
    planner = _planner()
    env = TransformedEnv(
        SerialEnv(2, functools.partial(make_env, "halfcheetah")), planner.make_primer()
    )
    td = env.reset()
    assert td["planner_mean"].shape == (2, 4, 2) and not td["planner_mean"].any()
    td["planner_mean"] = torch.ones(2, 4, 2)
    td["action"] = torch.zeros(2, 6)
    td = env.step(td)
    torch.testing.assert_close(td["next", "planner_mean"], torch.ones(2, 4, 2))  # carried
    nxt = td["next"].clone()
    nxt["_reset"] = torch.tensor([[True], [False]])
    nxt = env.reset(nxt)
    assert not nxt["planner_mean"][0].any() and (nxt["planner_mean"][1] == 1).all()
    env.close()


# ------------------------------------------------------------------ robustness and protocol
class NaNModel(LQRModel):
    """Diverges (NaN reward) for actions with a[0] > 0, or everywhere."""

    def __init__(self, everywhere=False):
        self.everywhere = everywhere

    def reward(self, z, a):
        r = super().reward(z, a)
        bad = torch.ones_like(r, dtype=torch.bool) if self.everywhere else a[:, :1] > 0
        return r.masked_fill(bad, torch.nan)


def test_nan_returns_are_worst_score_and_all_nan_falls_back():
    prior = LQRPrior()
    partly = DPGuidedMPPIPlanner(NaNModel(), LQRCritic(), SPEC, num_samples=64, num_elites=8)
    action, plan = partly.plan(X0.repeat(2, 1))
    assert torch.isfinite(plan).all() and (plan[..., 0] <= 0).all() and partly.fallback_count == 0
    broken = DPGuidedMPPIPlanner(
        NaNModel(everywhere=True),
        LQRCritic(),
        SPEC,
        prior=prior,
        num_samples=64,
        num_elites=8,
        num_prior_samples=4,
    )
    action, plan = broken.plan(X0.repeat(2, 1))
    torch.testing.assert_close(plan, prior.sample_chunks(X0.repeat(2, 1), 1)[:, 0])
    assert broken.fallback_count == 2
    no_prior = DPGuidedMPPIPlanner(
        NaNModel(everywhere=True), LQRCritic(), SPEC, num_samples=16, num_elites=4
    )
    prev = torch.full((1, 4, 2), 0.5)
    action, plan = no_prior.plan(X0, prev)
    torch.testing.assert_close(plan, torch.cat([prev[:, 1:], torch.zeros(1, 1, 2)], 1))
    assert no_prior.fallback_count == 1


class FusedModel(nn.Module):
    """A user's nn.Module world model with a fused step and dropout (planned in eval mode)."""

    obs_dim = 4

    def __init__(self):
        super().__init__()
        self.drop = nn.Dropout(0.5)
        self.fused_calls, self.step_rows = 0, []

    def encode(self, obs):
        return self.drop(obs)

    def next_and_reward(self, z, a):
        self.fused_calls += 1
        self.step_rows.append(z)
        return LQRModel().next(z, a), LQRModel().reward(z, a)

    def next(self, z, a):  # used only to continue prior chunks
        raise AssertionError("the fused step should be used")


def test_custom_module_uses_fused_step_and_eval_mode():
    model = FusedModel().train()
    planner = DPGuidedMPPIPlanner(
        model, LQRCritic(), SPEC, num_samples=32, num_elites=4, iterations=2
    )
    torch.manual_seed(0)
    first = planner.plan(X0)[0]
    torch.manual_seed(0)
    torch.testing.assert_close(planner.plan(X0)[0], first)  # dropout off while planning
    assert model.fused_calls == 2 * 2 * 4 and model.training  # training flag restored


def test_prior_candidates_are_imagined_once_per_call():
    """The prior's sequences are fixed for the call and the model is deterministic: they are
    imagined once, in the first iteration's batch (only the Gaussian candidates are re-imagined)."""
    model = FusedModel()
    planner = DPGuidedMPPIPlanner(
        model,
        LQRCritic(),
        SPEC,
        prior=LQRPrior(noise=0.3),
        num_samples=32,
        num_prior_samples=8,
        num_elites=4,
        iterations=3,
    )
    planner.plan(X0)
    rows = [len(z) for z in model.step_rows[:: planner.horizon]]  # rows of each iteration
    assert rows == [len(X0) * 32, len(X0) * 24, len(X0) * 24]  # all, then the Gaussian ones


def test_actor_prior_and_bad_arguments():
    actor = make_diffusion_actor(4, 2, chunk=4, hidden=16, blocks=1, emb_dim=8, in_key="latent")
    planner = _planner(actor, num_prior_samples=4)
    assert isinstance(planner.prior, DiffusionChunkPolicy)
    assert SPEC.is_in(planner.plan(X0)[0])
    with pytest.raises(ValueError):
        _planner(terminal="q")
    with pytest.raises(ValueError):
        _planner(terminal="bogus")
    with pytest.raises(ValueError, match="readout"):
        _planner(readout="median")
    with pytest.raises(ValueError):
        _planner(num_elites=1000)


class _ObservationCondition(nn.Module):
    """A prior condition that reads the observation: ``[z, 2 s]`` (recorded when built)."""

    reads_observation = True

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, z, obs=None):
        self.seen.append(obs)
        return torch.cat([z, 2 * obs], -1)


def test_prior_condition_reads_the_root_observation_only():
    """The prior is sampled at ``prior_condition(z, s)`` of the real state; a condition that
    reads the observation refuses the settings that sample the prior at imagined latents."""
    condition, conds = _ObservationCondition(), []
    prior = LQRPrior(chunk=4)
    sample = prior.sample_chunks
    prior.sample_chunks = lambda cond, n, **kw: conds.append(cond) or sample(cond[:, :4], n)
    planner = _planner(prior, prior_condition=condition, num_prior_samples=8, horizon=4)
    planner.plan(X0)
    assert len(condition.seen) == 1 and torch.equal(condition.seen[0], X0)
    assert len(conds) == 1 and torch.equal(conds[0], torch.cat([X0, 2 * X0], -1))
    for bad in ({"horizon": 5}, {"terminal": "q"}):
        with pytest.raises(ValueError, match="sampled only at the real state"):
            _planner(LQRPrior(chunk=4), prior_condition=condition, **bad)


def test_missing_observation_key_names_it():
    """A TD without the observation key fails with a ``KeyError`` that names it."""
    planner = _planner(observation_key="obs")
    td = TensorDict(observation=X0, batch_size=[1])
    for call in (planner, planner.planning):
        with pytest.raises(KeyError, match=r"'obs'.*observation.*observation_key="):
            call(td.clone())


PRIORS = ["diffusion actor", "gaussian actor", "gaussian", None]


@pytest.mark.parametrize(
    "prior_kind,terminal", [(p, t) for p in PRIORS for t in TERMINALS if p or t != "q"]
)
def test_modip_modules_in_every_mode(prior_kind, terminal):
    wm, critic, _ = _small_modules()
    if terminal == "behaviour_value":
        critic = Critic(10, 6, mlp_dim=32, behaviour_value=True)
    prior = {
        "diffusion actor": make_diffusion_actor(
            10, 6, hidden=16, blocks=1, emb_dim=8, in_key="latent"
        ),
        "gaussian actor": make_gaussian_actor(10, 6, mlp_dim=16, in_key="latent"),
        "gaussian": GaussianChunkPolicy(10, 6, mlp_dim=16),
        None: None,
    }[prior_kind]
    spec = Bounded(-1.0, 1.0, shape=(6,))
    kwargs = {"num_samples": 16, "num_prior_samples": 4, "num_elites": 4, "iterations": 2}
    modes = [{"policy_only": True}] if prior is not None else []
    for mode in [{}, *modes]:
        planner = DPGuidedMPPIPlanner(
            wm, critic, spec, prior=prior, terminal=terminal, **kwargs, **mode
        )
        action, plan = planner.plan(torch.randn(3, 17))
        assert spec.is_in(action) and plan.shape == (3, 4, 6) and torch.isfinite(plan).all()


# ------------------------------------------------------------------ fused / compiled evaluation
def _protocol_rollout(wm, critic, z, actions):
    rewards = []
    for a in actions:
        rewards.append(wm.reward(z, a).squeeze(-1))
        z = wm.next(z, a)
    return torch.stack(rewards), z, critic.value(z)


@pytest.mark.parametrize("sparse_reward", [False, True])
def test_fused_evaluator_matches_modules_and_follows_updates(sparse_reward):
    wm, critic, _ = _small_modules(sparse_reward)
    fused = FusedLatentRollout.maybe(wm, critic)
    assert fused is not None and FusedLatentRollout.maybe(LQRModel(), LQRCritic()) is None
    z, actions = wm.encode(torch.randn(64, 17)), torch.rand(4, 64, 6) * 2 - 1
    with torch.no_grad():
        for _ in range(2):
            rewards, z_end, value = _protocol_rollout(wm, critic, z, actions)
            fused_rewards, fused_z, alive = fused.rollout(z, actions)
            assert alive is None  # no termination head
            torch.testing.assert_close(fused_rewards, rewards, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(fused_z, z_end, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(fused.value(fused_z), value, atol=1e-5, rtol=1e-5)
            wm.dynamics[1].weight.mul_(1.5)  # a training step: the evaluator sees it
            critic.v_nets[0][0].bias.add_(0.3)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("terminal", ["value", "q"])
def test_termination_head_ends_imagined_rewards_and_values(fused, terminal):
    """A rollout earns the reward of the step that reaches a predicted termination and nothing
    after it (no later reward, no terminal value); a head that never fires changes nothing, and
    ``termination=False`` ignores the head."""
    wm, critic, prior = _small_modules()
    torch.manual_seed(0)
    with_head = LatentWorldModel(17, 6, latent_dim=10, enc_dim=32, mlp_dim=32, termination=True)
    missing, _ = with_head.load_state_dict(wm.state_dict(), strict=False)  # same model + head
    assert all(key.startswith("termination_head.") for key in missing)
    spec = Bounded(-1.0, 1.0, shape=(6,))

    def scores(model, bias, **kwargs):
        if model.termination_head is not None:
            with torch.no_grad():
                model.termination_head[-1].weight.zero_()
                model.termination_head[-1].bias.fill_(bias)
        planner = DPGuidedMPPIPlanner(
            model, critic, spec, prior=prior, terminal=terminal, fused=fused, **kwargs
        )
        torch.manual_seed(3)  # the "q" terminal samples the prior
        generator = torch.Generator().manual_seed(1)
        obs = torch.randn(5, 17, generator=generator)
        seqs = torch.rand(5, 3, 4, 6, generator=generator) * 2 - 1
        return planner.score(obs, seqs), obs, seqs

    plain, obs, seqs = scores(wm, 0.0)
    never, _, _ = scores(with_head, -10.0)
    ignored, _, _ = scores(with_head, 10.0, termination=False)
    always, _, _ = scores(with_head, 10.0)
    torch.testing.assert_close(never, plain)
    torch.testing.assert_close(ignored, plain)
    with torch.no_grad():  # the first step's reward only
        z = wm.encode(obs).repeat_interleave(3, dim=0)
        first = wm.reward(z, seqs.reshape(15, 4, 6)[:, 0]).view(5, 3)
    torch.testing.assert_close(always, first)


@pytest.mark.parametrize("fused", [False, True])
def test_behaviour_value_terminal_scores_rewards_plus_v_beta(fused):
    """``terminal="behaviour_value"``: Eq. (6) with V_β(z_H) in place of V(z_H); a critic
    without the head is refused at construction."""
    wm, _, prior = _small_modules()
    critic = Critic(10, 6, mlp_dim=32, behaviour_value=True)
    for head in [*critic.v_nets, critic.vb_net]:
        head[-1].reset_parameters()
    spec = Bounded(-1.0, 1.0, shape=(6,))
    generator = torch.Generator().manual_seed(1)
    obs = torch.randn(5, 17, generator=generator)
    seqs = torch.rand(5, 3, 4, 6, generator=generator) * 2 - 1

    def scores(terminal):
        planner = DPGuidedMPPIPlanner(
            wm, critic, spec, prior=prior, terminal=terminal, fused=fused, gamma=0.9
        )
        return planner.score(obs, seqs)

    with torch.no_grad():
        z = wm.encode(obs).repeat_interleave(3, dim=0)
        rewards, z_end, _ = _protocol_rollout(wm, critic, z, seqs.reshape(15, 4, 6).transpose(0, 1))
        ret = (0.9 ** torch.arange(4.0)).unsqueeze(1).mul(rewards).sum(0)
        expected = ret + 0.9**4 * critic.behaviour_value(z_end).squeeze(-1)
    torch.testing.assert_close(scores("behaviour_value"), expected.view(5, 3))
    assert not torch.allclose(scores("value"), expected.view(5, 3))
    with pytest.raises(ValueError, match="behaviour_value=True"):
        DPGuidedMPPIPlanner(wm, Critic(10, 6, mlp_dim=32), spec, terminal="behaviour_value")


def test_bfloat16_keeps_rewards_and_values_in_float32():
    """Under bfloat16 the heads' output layers run in float32, in the modules and the fused
    evaluator: a V of ~400 in bfloat16 is a multiple of 2, coarser than its spread over states."""
    wm, critic, _ = _small_modules()
    with torch.no_grad():
        for head, level in [(wm.reward_head, 5.0), *((v, 400.0) for v in critic.v_nets)]:
            head[-1].weight.mul_(10.0)
            head[-1].bias.fill_(level)
    z, a = wm.encode(torch.randn(256, 17)), torch.rand(1, 256, 6) * 2 - 1
    fused = FusedLatentRollout(wm, critic, dtype=torch.bfloat16)
    with torch.no_grad():
        value, reward = critic.value(z).squeeze(-1), wm.reward(z, a[0]).squeeze(-1)
        with torch.autocast("cpu", torch.bfloat16):
            amp = critic.value(z).squeeze(-1), wm.reward(z, a[0]).squeeze(-1)
        fused_out = fused.value(z).squeeze(-1), fused.rollout(z, a)[0][0]
    assert 0.05 < value.std() < 1.0  # finer than bfloat16's step at 400
    for amp_value, amp_reward in (amp, fused_out):
        assert amp_value.dtype == amp_reward.dtype == torch.float32
        assert (amp_value - value).abs().max() < 0.1 * value.std()
        assert (amp_reward - reward).abs().max() < 0.1 * reward.std()


def _assert_compiled_plans_like_eager(make, obs):
    eager, compiled = make(), make(compile=True)
    torch.manual_seed(0)
    expected = eager.plan(obs)
    for planner in (compiled, pickle.loads(pickle.dumps(compiled))):  # as sent to a worker
        torch.manual_seed(0)
        torch.testing.assert_close(planner.plan(obs), expected, atol=1e-4, rtol=1e-4)


def test_compiled_fused_planner_matches_eager():
    """``compile=True`` on our modules: the fused evaluator, compiled (the slowest test here)."""
    _assert_compiled_plans_like_eager(_small_modip_planner, torch.randn(2, 17))


def test_compiled_protocol_planner_matches_eager():
    """``compile=True`` on other objects compiles the plain protocol loop."""
    _assert_compiled_plans_like_eager(lambda **kw: _planner(LQRPrior(noise=0.3), **kw), X0)


# ------------------------------------------------------------------ as a Collector policy on MuJoCo
def _small_modules(sparse_reward=False):
    torch.manual_seed(0)
    wm = LatentWorldModel(17, 6, latent_dim=10, enc_dim=32, mlp_dim=32, sparse_reward=sparse_reward)
    critic = Critic(10, 6, mlp_dim=32)
    for head in [wm.reward_head, *critic.v_nets, critic.q_net]:
        head[-1].reset_parameters()  # zero-initialised for training: non-trivial returns here
    prior = DiffusionChunkPolicy(10, 6, hidden=32, blocks=1, emb_dim=16, denoising_steps=2)
    return wm, critic, prior


def _small_modip_planner(**kwargs):
    wm, critic, prior = _small_modules()
    spec = Bounded(-1.0, 1.0, shape=(6,))
    return DPGuidedMPPIPlanner(
        wm,
        critic,
        spec,
        prior=prior,
        num_samples=32,
        num_prior_samples=4,
        num_elites=4,
        iterations=2,
        **kwargs,
    )


class RecordingPlanner(DPGuidedMPPIPlanner):
    """Records the warm-start mean each call receives and the plan it returns."""

    def plan(self, obs, prev_mean=None, is_init=None):
        action, mean = super().plan(obs, prev_mean, is_init)
        self.calls.append((prev_mean.clone(), mean.clone()))
        return action, mean


@pytest.mark.parametrize("batched", [None, SerialEnv, ParallelEnv])
def test_collector_on_halfcheetah(batched):
    num_envs = 0 if batched is None else 2
    planner = _small_modip_planner(exploration_std=0.1)
    planner.__class__, planner.calls = RecordingPlanner, []
    make = functools.partial(make_env, "halfcheetah", seed=0)
    if num_envs == 0:  # TorchRL's primer protocol: the collector appends the primer itself
        env = make().append_transform(StepCounter(max_steps=3))
    else:
        primer = planner.make_primer()
        env = TransformedEnv(batched(num_envs, make), Compose(StepCounter(max_steps=3), primer))
    frames = 8 * max(num_envs, 1)
    collector = Collector(
        env,
        policy=planner,
        frames_per_batch=frames,
        total_frames=frames,
        auto_register_policy_transforms=True,
    )
    planner.calls.clear()  # the collector's dry run
    data = next(iter(collector))
    collector.shutdown()
    data = data.reshape(-1, 8) if num_envs else data.reshape(1, 8)
    assert data["action"].abs().max() <= 1 and data["planner_mean"].shape[-2:] == (4, 6)
    # every env receives its own previous plan, and zeros after each reset (every 3 steps)
    received = torch.stack([c[0] for c in planner.calls], 1).view(-1, 8, 4, 6)
    returned = torch.stack([c[1] for c in planner.calls], 1).view(-1, 8, 4, 6)
    torch.testing.assert_close(returned, data["planner_mean"])
    for t in range(8):
        if t % 3 == 0:
            assert not received[:, t].any()
        else:
            torch.testing.assert_close(received[:, t], returned[:, t - 1])


def test_planner_pickles_and_serves_a_multi_process_collector_after_a_collector():
    """Evaluate with a ``Collector``, then pickle the planner, save it and hand it to a
    ``MultiSyncCollector`` (the collector registers itself with its policy by weak reference)."""
    planner = _small_modip_planner()
    make = functools.partial(make_env, "halfcheetah", seed=0)
    kwargs = {"frames_per_batch": 4, "total_frames": 4, "auto_register_policy_transforms": True}
    collector = Collector(make(), policy=planner, **kwargs)
    next(iter(collector))
    collector.shutdown()
    pickle.loads(pickle.dumps(planner))
    torch.save(planner, io.BytesIO())
    # The collector's shutdown leaves its weight-sync scheme running, and the scheme's __del__
    # blocks at interpreter exit (torchrl 0.14.1): pass one and shut it down here.
    scheme = MultiProcessWeightSyncScheme()
    collector = MultiSyncCollector(
        [make], policy=planner, weight_sync_schemes={"policy": scheme}, **kwargs
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
        scheme.shutdown()
    assert batch.numel() == 4 and batch["action"].abs().max() <= 1
