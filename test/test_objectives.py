"""Tests of MODIPLoss, DiffusionBCLoss and TDMPC2PolicyLoss, in the style of TorchRL's loss
tests."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SoftUpdate

from torchrl_modip.modules import (
    Critic,
    DiffusionChunkPolicy,
    GaussianChunkPolicy,
    LatentWorldModel,
    get_chunk_policy,
    make_diffusion_actor,
    make_gaussian_actor,
)
from torchrl_modip.objectives import (
    DiffusionBCLoss,
    MODIPLoss,
    RunningScale,
    TDMPC2PolicyLoss,
    value_advantage_loss,
)

# Losses built without a SoftUpdate warn about their target parameters; that is intended here.
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")

OBS, ACT, LATENT, MLP = 5, 2, 10, 32
B, T = 6, 3

# Which parameter groups each loss term trains (TD-MPC2's split, see MODIPLoss's docstring).
OWNERS = {
    "loss_consistency": {"encoder", "dynamics"},
    "loss_reward": {"encoder", "dynamics", "reward_head"},
    "loss_q": {"encoder", "q_net"},
    "loss_value": {"v_nets", "a_nets"},
}


def _perturb_(module: nn.Module) -> nn.Module:
    """Move every parameter off its (partly zero) init so that every gradient path is open."""
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return module


def _models(sparse: bool = False) -> tuple[LatentWorldModel, Critic]:
    world_model = LatentWorldModel(
        OBS, ACT, latent_dim=LATENT, enc_dim=MLP, mlp_dim=MLP, sparse_reward=sparse
    )
    return _perturb_(world_model), _perturb_(Critic(LATENT, ACT, mlp_dim=MLP))


def _slice(batch: int = B, horizon: int = T, *, terminated=None, truncated=None) -> TensorDict:
    shape = (batch, horizon, 1)
    flags = torch.zeros(shape, dtype=torch.bool)
    terminated = flags if terminated is None else terminated
    truncated = flags if truncated is None else truncated
    return TensorDict(
        {
            "observation": torch.randn(batch, horizon, OBS),
            "action": torch.rand(batch, horizon, ACT) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, horizon, OBS),
                "reward": torch.randn(shape),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
        },
        [batch, horizon],
    )


def _group(name: str) -> str:
    """``world_model_params.encoder.0.weight`` -> ``encoder``; ``critic_params.v_nets.1...``."""
    return name.split(".")[1]


def _grads_by_group(loss_module, loss: torch.Tensor) -> dict[str, list[float]]:
    loss_module.zero_grad(set_to_none=True)
    loss.backward()
    norms: dict[str, list[float]] = {}
    for name, p in loss_module.named_parameters():
        norm = 0.0 if p.grad is None else p.grad.norm().item()
        norms.setdefault(_group(name), []).append(norm)
    return norms


# ---------------------------------------------------------------- AFU value-advantage function


# v, a, q, y -> Z (the same for every reading: Upsilon equals V in value)
CASES = [
    (2.0, -0.5, 1.0, 1.0, 0.25),  # x = v - y = 1 >= 0, v + a = 1.5: (x + a)^2
    (2.0, -1.5, 1.0, 1.0, 0.25),  # x = 1 >= 0, v + a = 0.5: (x + a)^2
    (0.0, 0.5, 0.2, 1.0, 1.25),  # x = -1 < 0, v + a = 0.5: x^2 + a^2
    (0.0, -0.5, 0.2, 1.0, 1.25),  # x = -1 < 0, v + a = -0.5: x^2 + a^2
]


@pytest.mark.parametrize(
    # dZ/dv per case, by hand from Eqs. (12)-(14) with rho = 0.8, under two readings:
    # defaults (AFU's code): I = 1[v + a < y], gradient on v scaled by rho = 0.8 where I = 1;
    # literal Eq. (13)-(14): I = 1[v + a < q], gradient on v scaled by 1 - rho = 0.2 where I = 1.
    "reading, dvs",
    [
        ({}, [1.0, -0.8, -1.6, -1.6]),  # I = 0, 1, 1, 1
        ({"rho_means": "reduced", "indicator_vs": "q"}, [1.0, -0.2, -2.0, -0.4]),  # I = 0,1,0,1
        ({"rho_means": "kept", "indicator_vs": "q"}, [1.0, -0.8, -2.0, -1.6]),
        ({"rho_means": "reduced", "indicator_vs": "target"}, [1.0, -0.2, -0.4, -0.4]),
    ],
)
@pytest.mark.parametrize("case", range(len(CASES)))
def test_value_advantage_loss_by_hand(reading, dvs, case):
    v, a, q, y, z = CASES[case]
    v, a = torch.tensor(v, requires_grad=True), torch.tensor(a, requires_grad=True)
    q, y = torch.tensor(q, requires_grad=True), torch.tensor(y, requires_grad=True)
    out = value_advantage_loss(v, a, q, y, rho=0.8, **reading)
    out.backward()
    torch.testing.assert_close(out, torch.tensor(z))
    torch.testing.assert_close(v.grad, torch.tensor(dvs[case]))
    x = CASES[case][0] - CASES[case][3]
    torch.testing.assert_close(
        a.grad, torch.tensor(2 * (x + CASES[case][1]) if x >= 0 else 2 * CASES[case][1])
    )
    assert q.grad is None and y.grad is None  # Q and the TD target are constants


@pytest.mark.parametrize(
    "kwargs", [{"rho": 1.5}, {"rho_means": "kept_fraction"}, {"indicator_vs": "value"}]
)
def test_value_advantage_reading_must_be_known(kwargs):
    with pytest.raises(ValueError, match="rho_means in"):
        MODIPLoss(*_models(), **kwargs)


# ---------------------------------------------------------------- MODIPLoss


def test_modip_output_keys_and_total():
    loss = MODIPLoss(*_models())
    out = loss(_slice())
    assert set(out.keys()) == set(loss.out_keys)
    assert all(v.shape == () and torch.isfinite(v) for v in out.values())
    manual = sum(out[k] for k in OWNERS)
    torch.testing.assert_close(MODIPLoss.total(out), manual)


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("coupled", [False, True])
def test_modip_each_loss_trains_only_its_parameters(sparse, coupled):
    world_model, critic = _models(sparse)
    actor = make_gaussian_actor(LATENT, ACT, chunk=2, mlp_dim=MLP) if coupled else None
    loss = MODIPLoss(world_model, critic, policy_coupled=coupled, actor=actor)
    td = _slice()
    out = loss(td)
    assert not any(v.requires_grad for k, v in out.items() if not k.startswith("loss_"))
    for key, owners in OWNERS.items():
        grads = _grads_by_group(loss, out[key])
        out = loss(td)  # fresh graph for the next term
        for group, norms in grads.items():
            if group in owners:
                assert all(n > 0 for n in norms), f"{key} sends no gradient to part of {group}"
            else:
                assert all(n == 0 for n in norms), f"{key} leaks a gradient into {group}"
    for name in ("target_world_model_params", "target_critic_params"):
        targets = getattr(loss, name)
        assert all(not p.requires_grad and p.grad is None for p in targets.values(True, True))
    assert all(p.grad is None for p in (actor.parameters() if coupled else ()))


def test_modip_input_unchanged():
    loss = MODIPLoss(*_models())
    td = _slice()
    before = td.clone()
    loss(td)
    assert set(td.keys(True)) == set(before.keys(True))
    assert (td == before).all()


def test_modip_set_keys():
    world_model, critic = _models()
    loss = MODIPLoss(world_model, critic)
    td = _slice()
    torch.manual_seed(0)
    ref = loss(td)
    renamed = td.rename_key_("observation", "obs").rename_key_(
        ("next", "observation"), ("next", "obs")
    )
    renamed = renamed.rename_key_(("next", "reward"), ("next", "rew"))
    loss.set_keys(observation="obs", reward="rew")
    assert "obs" in loss.in_keys and ("next", "rew") in loss.in_keys
    torch.manual_seed(0)
    out = loss(renamed)
    for k in ref.keys():
        torch.testing.assert_close(out[k], ref[k])
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(latent="z")


def test_modip_rejects_actor_mismatch():
    with pytest.raises(ValueError, match="actor"):
        MODIPLoss(*_models(), policy_coupled=True)
    with pytest.raises(ValueError, match="actor"):
        MODIPLoss(*_models(), actor=make_gaussian_actor(LATENT, ACT, mlp_dim=MLP))


def _constant_target_values_(loss: MODIPLoss, value: float) -> None:
    """Make both EMA value heads output ``value`` everywhere."""
    for head in loss.target_critic_params["v_nets"].values():
        last = head[str(len(head.keys()) - 1)]
        last["weight"].zero_()
        last["bias"].fill_(value)


def test_modip_td_target_terminated_vs_truncated():
    """Eq. (9) by hand: y = r + gamma (1 - terminated) Vbar; truncation still bootstraps."""
    world_model, critic = _models()
    loss = MODIPLoss(world_model, critic, gamma=0.9)
    _constant_target_values_(loss, 2.0)
    terminated = torch.tensor([True, False, False, False]).view(4, 1, 1)
    truncated = torch.tensor([False, True, False, True]).view(4, 1, 1)
    td = _slice(4, 1, terminated=terminated, truncated=truncated)
    reward = td["next", "reward"]
    expected = reward + 0.9 * 2.0 * (~terminated).float()
    out = loss(td)
    torch.testing.assert_close(out["td_target"], expected.mean())
    # ... and it is what Q regresses to (Eq. (10), T = 1: a plain batch mean)
    q = critic.q(world_model.encode(td["observation"]), td["action"])
    torch.testing.assert_close(out["loss_q"], 0.1 * ((q - expected) ** 2).mean())


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_modip_n_step_targets_by_hand(n):
    """``td_steps=n``: y_t sums the slice's next min(n, T - t) rewards, then bootstraps from
    the constant Vbar = 2 with the discount left; a termination ends both (slice 1's step 1)."""
    world_model, critic = _models()
    loss = MODIPLoss(world_model, critic, gamma=0.9, td_steps=n)
    _constant_target_values_(loss, 2.0)
    horizon = 3
    terminated = torch.zeros(2, horizon, 1, dtype=torch.bool)
    terminated[1, 1] = True
    td = _slice(2, horizon, terminated=terminated, truncated=torch.zeros_like(terminated))
    r = td["next", "reward"][..., 0]
    expected = torch.zeros(2, horizon)
    for b in range(2):
        for t in range(horizon):
            ret, disc = 0.0, 1.0
            for k in range(t, min(t + n, horizon)):
                ret += disc * r[b, k]
                disc *= 0.9 * (not terminated[b, k, 0])
            expected[b, t] = ret + disc * 2.0
    weights = 0.99 ** torch.arange(horizon) / horizon
    q = critic.q(world_model.encode(td["observation"]), td["action"])[..., 0]
    out = loss(td)
    torch.testing.assert_close(out["td_target"], expected.mean())
    torch.testing.assert_close(out["loss_q"], 0.1 * (((q - expected) ** 2).mean(0) * weights).sum())
    if n == 1:  # Eq. (9)
        one_step = r + 0.9 * 2.0 * (~terminated[..., 0]).float()
        torch.testing.assert_close(expected, one_step)
    with pytest.raises(ValueError, match="td_steps"):
        MODIPLoss(world_model, critic, td_steps=0)


def test_modip_losses_by_hand_single_step():
    """T = 1: Eqs. (7), (8), (10), (15) reduce to plain batch means."""
    world_model, critic = _models()
    loss = MODIPLoss(world_model, critic, gamma=0.9)
    td = _slice(horizon=1)
    out = loss(td)
    s, a, s1 = td["observation"][:, 0], td["action"][:, 0], td["next", "observation"][:, 0]
    r = td["next", "reward"][:, 0]
    with torch.no_grad():
        z, z1 = world_model.encode(s), world_model.encode(s1)  # target == online at init
        y = r + 0.9 * critic.v(z1).min(0).values
        q = critic.q(z, a)
        va = value_advantage_loss(critic.v(z), critic.advantage(z, a), q, y, 0.8)
    torch.testing.assert_close(
        out["loss_consistency"], 4.0 * ((world_model.next(z, a) - z1) ** 2).mean()
    )
    torch.testing.assert_close(
        out["loss_reward"], 0.5 * ((world_model.reward(z, a) - r) ** 2).mean()
    )
    torch.testing.assert_close(out["loss_value"], 0.1 * va.mean())
    torch.testing.assert_close(out["td_target"], y.mean())


def test_modip_sparse_reward_is_bce_on_scaled_reward():
    """Sparse rewards in [0, reward_max] (kitchen: subtasks solved): BCE on r / reward_max."""
    world_model = _perturb_(
        LatentWorldModel(
            OBS, ACT, latent_dim=LATENT, enc_dim=MLP, mlp_dim=MLP, sparse_reward=True, reward_max=3
        )
    )
    critic = _perturb_(Critic(LATENT, ACT, mlp_dim=MLP))
    td = _slice(horizon=1)
    td["next", "reward"] = torch.randint(0, 4, (B, 1, 1)).float()
    out = MODIPLoss(world_model, critic)(td)
    logits = world_model.reward_logits(world_model.encode(td["observation"]), td["action"])
    bce = nn.functional.binary_cross_entropy_with_logits(logits, td["next", "reward"] / 3)
    torch.testing.assert_close(out["loss_reward"], 0.5 * bce)


def _terminating_models() -> tuple[LatentWorldModel, Critic]:
    world_model = LatentWorldModel(
        OBS, ACT, latent_dim=LATENT, enc_dim=MLP, mlp_dim=MLP, termination=True
    )
    return _perturb_(world_model), _perturb_(Critic(LATENT, ACT, mlp_dim=MLP))


def test_modip_termination_loss_by_hand_and_what_it_trains():
    """With a termination head: BCE of ``terminated`` from the unrolled latent ``zhat_{t+1}``,
    training the encoder, the dynamics and the head only."""
    world_model, critic = _terminating_models()
    loss = MODIPLoss(world_model, critic, termination_coef=2.0)
    terminated = torch.rand(B, 1, 1) < 0.5
    td = _slice(horizon=1, terminated=terminated)
    out = loss(td)
    assert set(out.keys()) == set(loss.out_keys) and "loss_termination" in loss.out_keys
    z_next = world_model.next(world_model.encode(td["observation"][:, 0]), td["action"][:, 0])
    bce = nn.functional.binary_cross_entropy_with_logits(
        world_model.termination_logits(z_next), terminated[:, 0].float()
    )
    torch.testing.assert_close(out["loss_termination"], 2.0 * bce)
    grads = _grads_by_group(loss, out["loss_termination"])
    for group, norms in grads.items():
        trained = group in {"encoder", "dynamics", "termination_head"}
        assert all((n > 0) == trained for n in norms), group
    assert "loss_termination" not in MODIPLoss(*_models())(td).keys()


def test_termination_head_learns_which_steps_end_the_episode():
    """Steps whose action's first coordinate exceeds 0.5 terminate: after a short fit the head
    predicts them one imagined step ahead (``terminates``), and not the others."""
    torch.manual_seed(0)
    world_model, critic = _terminating_models()
    loss = MODIPLoss(world_model, critic)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(300):
        td = _slice(batch=64, horizon=2)
        td["action"] = torch.rand(64, 2, ACT) * 2 - 1
        td["next", "terminated"] = td["action"][..., :1] > 0.5
        optim.zero_grad()
        loss(td)["loss_termination"].backward()
        optim.step()
    obs, action = torch.randn(512, OBS), torch.rand(512, ACT) * 2 - 1
    with torch.no_grad():
        predicted = world_model.terminates(world_model.next(world_model.encode(obs), action))
    ends = action[:, 0] > 0.5
    assert predicted[ends].float().mean() > 0.9 and predicted[~ends].float().mean() < 0.1


def test_modip_rollout_weights_and_normalisation():
    """With lambda_roll = 0 only step 0 counts, divided by T (TD-MPC2's normalisation)."""
    world_model, critic = _models()
    td = _slice()
    out = MODIPLoss(world_model, critic, rollout_coef=0.0)(td)
    first = MODIPLoss(world_model, critic)(td[:, :1])
    for key in OWNERS:
        torch.testing.assert_close(out[key] * T, first[key])


def test_modip_soft_update_moves_targets():
    world_model, critic = _models()
    loss = MODIPLoss(world_model, critic)
    updater = SoftUpdate(loss, tau=0.5)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    optim.zero_grad()
    MODIPLoss.total(loss(_slice())).backward()
    optim.step()
    online = loss.world_model_params["encoder", "0", "weight"].detach().clone()
    target = loss.target_world_model_params["encoder", "0", "weight"].clone()
    assert (online - target).abs().max() > 0
    updater.step()
    moved = loss.target_world_model_params["encoder", "0", "weight"]
    torch.testing.assert_close(moved, 0.5 * (online + target))
    v_online = loss.critic_params["v_nets", "0", "0", "weight"]
    v_target = loss.target_critic_params["v_nets", "0", "0", "weight"]
    assert not torch.equal(v_online, v_target)  # updated halfway, not copied


class _CountingSampler(nn.Module):
    """Chunk policy returning a fixed action, counting ``sample_chunks`` calls."""

    def __init__(self, action: float, chunk: int = 2):
        super().__init__()
        self.action, self.chunk, self.action_dim, self.calls = action, chunk, ACT, 0

    def sample_chunks(self, cond, num_samples, *, generator=None):
        self.calls += 1
        return cond.new_full((*cond.shape[:-1], num_samples, self.chunk, ACT), self.action)


def test_default_loss_never_samples_a_policy(monkeypatch):
    calls = []
    for cls in (DiffusionChunkPolicy, GaussianChunkPolicy):
        for method in ("sample_chunks", "bc_loss", "forward"):
            monkeypatch.setattr(cls, method, lambda *a, _m=method, **k: calls.append(_m))
    _ = make_diffusion_actor(LATENT, ACT, hidden=MLP, emb_dim=8)  # a policy exists...
    MODIPLoss(*_models())(_slice())  # ... and the default loss never touches it
    assert calls == []


def test_coupled_target_uses_first_action_from_actor():
    """Table 4 variant: y = r + gamma (1 - d) Qbar(hbar(s'), a'), a' from the actor at hbar(s')."""
    world_model, critic = _models()
    sampler = _CountingSampler(action=0.3)
    loss = MODIPLoss(world_model, critic, gamma=0.9, policy_coupled=True, actor=sampler)
    td = _slice(terminated=torch.rand(B, T, 1) > 0.5)
    out = loss(td)
    assert sampler.calls == 1  # one batched call for all B x T next states
    with torch.no_grad():
        z1 = world_model.encode(td["next", "observation"])
        a1 = torch.full((B, T, ACT), 0.3)
        d = td["next", "terminated"].float()
        y = td["next", "reward"] + 0.9 * (1 - d) * critic.q(z1, a1)
    torch.testing.assert_close(out["td_target"], y.mean())
    assert set(out.keys()) == set(MODIPLoss(world_model, critic)(td).keys())


def test_independent_targets_leave_a_coupled_loss_policy_free_within_the_block():
    """Pretraining with ``policy_coupled``: Eq. (9)'s target, no draw from the (uncloned)
    policy; after the block the coupled target again."""
    world_model, critic = _models()
    sampler = _CountingSampler(action=0.3)
    loss = MODIPLoss(world_model, critic, policy_coupled=True, actor=sampler)
    td = _slice()
    with loss.independent_targets():
        independent = loss(td)["td_target"]
    assert sampler.calls == 0 and loss.policy_coupled
    torch.testing.assert_close(independent, MODIPLoss(world_model, critic)(td)["td_target"])
    loss(td)
    assert sampler.calls == 1


def test_coupled_loss_with_diffusion_actor():
    actor = make_diffusion_actor(LATENT, ACT, chunk=2, denoising_steps=3, hidden=MLP, emb_dim=8)
    loss = MODIPLoss(*_models(), policy_coupled=True, actor=actor)
    out = loss(_slice())
    assert torch.isfinite(MODIPLoss.total(out))


# ---------------------------------------------------------------- value learning sanity


def test_value_learns_optimal_not_behaviour_value():
    """One state, two actions (+1: reward 1, -1: reward 0), uniform behaviour, gamma = 0.9.

    Optimal value 1 / (1 - gamma) = 10; the behaviour policy's value is 5. AFU's
    value-advantage loss makes V track max_a Q from this data without any policy. (Two actions:
    with uniform continuous actions and a step reward r = 1[a > 0], the advantage heads must fit
    a discontinuity, and with rho = 0.8 V drifted above the optimum in our runs.)
    """
    torch.manual_seed(0)
    world_model = LatentWorldModel(3, 1, latent_dim=LATENT, enc_dim=MLP, mlp_dim=MLP)
    critic = Critic(LATENT, 1, mlp_dim=MLP)
    loss = MODIPLoss(world_model, critic, gamma=0.9, value_coef=1.0)
    updater = SoftUpdate(loss, tau=0.1)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
    obs = torch.ones(32, 1, 3)
    for _ in range(600):
        action = torch.randint(0, 2, (32, 1, 1)).float() * 2 - 1
        td = TensorDict(
            {
                "observation": obs,
                "action": action,
                "next": {
                    "observation": obs,
                    "reward": (action > 0).float(),
                    "terminated": torch.zeros(32, 1, 1, dtype=torch.bool),
                },
            },
            [32, 1],
        )
        optim.zero_grad()
        MODIPLoss.total(loss(td)).backward()
        optim.step()
        updater.step()
    with torch.no_grad():
        value = critic.value(world_model.encode(obs[:1, 0])).item()
    assert 8.5 < value < 11.5, value


# ---------------------------------------------------------------- DiffusionBCLoss


def _bc_batch(batch: int = 8, chunk: int = 2) -> TensorDict:
    return TensorDict(
        {
            "latent": torch.randn(batch, LATENT),
            "bc_latent": torch.randn(batch, LATENT),  # the frozen BC encoder's latent
            "action_chunk": torch.rand(batch, chunk, ACT) * 2 - 1,
        },
        [batch],
    )


def _actor(kind: str):
    if kind == "diffusion":
        return make_diffusion_actor(
            LATENT, ACT, chunk=2, denoising_steps=3, hidden=MLP, emb_dim=8, dropout=0.0
        )
    return make_gaussian_actor(LATENT, ACT, chunk=2, mlp_dim=MLP)


@pytest.mark.parametrize("kind", ["diffusion", "gaussian"])
def test_bc_loss_matches_policy_bc_loss(kind):
    actor = _actor(kind)
    loss = DiffusionBCLoss(actor)
    td = _bc_batch()
    before = td.clone()
    torch.manual_seed(0)
    out = loss(td)
    assert set(out.keys()) == {"loss_diffusion"} == set(loss.out_keys)
    torch.manual_seed(0)
    policy = get_chunk_policy(actor)
    torch.testing.assert_close(
        out["loss_diffusion"], policy.bc_loss(td["latent"], td["action_chunk"])
    )
    assert (td == before).all()


@pytest.mark.parametrize("kind", ["diffusion", "gaussian"])
def test_bc_loss_gradients(kind):
    """Gradients reach every actor parameter, never the condition (nor its encoder)."""
    actor, reg = _actor(kind), _actor(kind)
    loss = DiffusionBCLoss(actor, reg_actor=reg)
    td = _bc_batch()
    td["latent"].requires_grad_(True)
    for key in ("loss_diffusion", "loss_diffusion_reg"):
        actor.zero_grad(set_to_none=True)
        out = loss(td)
        out[key].backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
        assert all(p.grad is None for p in reg.parameters())
        assert td["latent"].grad is None


def test_bc_regulariser_samples_frozen_policy_and_scales():
    actor = _actor("diffusion")
    reg = copy.deepcopy(actor)
    reg_policy = get_chunk_policy(reg)
    sampled = []
    original = reg_policy.sample_chunks

    def counting(cond, n, **kwargs):
        sampled.append(cond)
        return original(cond, n, **kwargs)

    reg_policy.sample_chunks = counting
    loss = DiffusionBCLoss(actor, reg_actor=reg, reg_coef=1.0)
    assert not any(p.requires_grad for p in reg.parameters())
    assert all(p.requires_grad for p in actor.parameters())
    td = _bc_batch()
    torch.manual_seed(0)
    full = loss(td)["loss_diffusion_reg"]
    # a_reg is sampled at the frozen BC encoder's latents, not at the online encoder's
    assert len(sampled) == 1 and torch.equal(sampled[0], td["bc_latent"])
    loss.reg_coef = 0.25  # annealed by the trainer
    torch.manual_seed(0)
    torch.testing.assert_close(loss(td)["loss_diffusion_reg"], 0.25 * full)
    assert loss.out_keys == ["loss_diffusion", "loss_diffusion_reg"]


def test_bc_regulariser_reads_stored_targets_without_sampling():
    """With ``a_reg`` in the input (drawn when the step was stored) the frozen policy is not
    sampled and the regulariser is the policy's loss on those chunks."""
    actor = _actor("diffusion")
    reg = copy.deepcopy(actor)
    get_chunk_policy(reg).sample_chunks = None  # any sampling would fail
    loss = DiffusionBCLoss(actor, reg_actor=reg, reg_coef=0.5)
    td = _bc_batch().exclude("bc_latent")
    td["bc_action_chunk"] = torch.rand(8, 2, ACT) * 2 - 1
    torch.manual_seed(0)
    out = loss(td)
    policy = get_chunk_policy(actor)
    torch.manual_seed(0)
    policy.bc_loss(td["latent"], td["action_chunk"])  # the data term draws first
    expected = 0.5 * policy.bc_loss(td["latent"], td["bc_action_chunk"])
    torch.testing.assert_close(out["loss_diffusion_reg"], expected)


def test_bc_regulariser_must_be_a_copy():
    actor = _actor("gaussian")
    with pytest.raises(ValueError, match="shares parameters"):
        DiffusionBCLoss(actor, reg_actor=actor)


def test_bc_set_keys():
    actor = _actor("gaussian")
    loss = DiffusionBCLoss(actor)
    loss.set_keys(cond="z", action_chunk="chunks")
    assert loss.in_keys == ["z", "chunks"]
    td = _bc_batch().rename_key_("latent", "z").rename_key_("action_chunk", "chunks")
    assert torch.isfinite(loss(td)["loss_diffusion"])
    loss.set_keys(cond="latent")
    assert loss.in_keys == ["latent", "chunks"]
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(observation="obs")


def _bandit_value(steps: int = 1000, behaviour_value: bool = False, **reading):
    """V learned on a one-state bandit: reward = action ~ U[-1, 1] (the behaviour), gamma = 0.5.

    V* = max_a r / (1 - gamma) = 2; the behaviour policy's value is 0. With ``behaviour_value``
    also V_β's: ``(V, V_β)``.
    """
    torch.manual_seed(0)
    world_model = LatentWorldModel(2, 1, latent_dim=LATENT, enc_dim=16, mlp_dim=16)
    critic = Critic(LATENT, 1, mlp_dim=64, behaviour_value=behaviour_value)
    loss = MODIPLoss(world_model, critic, gamma=0.5, value_coef=1.0, **reading)
    updater = SoftUpdate(loss, tau=0.05)
    optim = torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=1e-3)
    obs, batch = torch.ones(256, 1, 2), 256
    for _ in range(steps):
        action = torch.rand(batch, 1, 1) * 2 - 1
        td = TensorDict(
            {
                "observation": obs,
                "action": action,
                "next": {
                    "observation": obs,
                    "reward": action.clone(),
                    "terminated": torch.zeros(batch, 1, 1, dtype=torch.bool),
                },
            },
            [batch, 1],
        )
        optim.zero_grad()
        MODIPLoss.total(loss(td)).backward()
        optim.step()
        updater.step()
    with torch.no_grad():
        z = world_model.encode(obs[:1, 0])
        value = critic.value(z).item()
        return (value, critic.behaviour_value(z).item()) if behaviour_value else value


def test_value_advantage_reading_learns_optimal_value():
    """With the default reading of rho (AFU's code), V ends within 12.5 % of V* = 2.

    The literal reading of Eqs. (13)-(14) (``rho_means="reduced", indicator_vs="q"``) reaches
    about 1.6 with the same budget (docs/design.md, "Which reading of ρ").
    """
    value = _bandit_value()
    assert abs(value - 2.0) <= 0.125 * 2.0, value


def test_behaviour_value_learns_the_data_policys_value_beside_the_optimal_one():
    """On the same bandit, the AFU heads learn V* = 2 and the V_β head the behaviour's 0."""
    value, behaviour = _bandit_value(behaviour_value=True)
    assert abs(value - 2.0) <= 0.125 * 2.0, value
    assert abs(behaviour) <= 0.2, behaviour


def test_behaviour_value_loss_by_hand_and_what_it_trains():
    """``loss_behaviour_value``: ``value_coef`` times the MSE of V_β(h(s)) to
    ``r + gamma (1 - d) Vbar_β(hbar(s'))``, training the V_β head only."""
    world_model, _ = _models()
    critic = _perturb_(Critic(LATENT, ACT, mlp_dim=MLP, behaviour_value=True))
    loss = MODIPLoss(world_model, critic, gamma=0.9, value_coef=0.3)
    last = str(len(critic.vb_net) - 1)
    with torch.no_grad():  # the EMA copy differs from the online head
        loss.target_critic_params["vb_net", last, "bias"].add_(1.0)
    td = _slice(horizon=1, terminated=torch.rand(B, 1, 1) < 0.5)
    out = loss(td)
    assert set(out.keys()) == set(loss.out_keys) and "loss_behaviour_value" in loss.out_keys
    with torch.no_grad():
        target_head = copy.deepcopy(critic.vb_net)
        target_head[-1].bias.add_(1.0)
        bootstrap = target_head(world_model.encode(td["next", "observation"][:, 0]))
        alive = 1 - td["next", "terminated"][:, 0].float()
        y = td["next", "reward"][:, 0] + 0.9 * alive * bootstrap
        value = critic.behaviour_value(world_model.encode(td["observation"][:, 0]))
        expected = 0.3 * ((value - y) ** 2).mean()
    torch.testing.assert_close(out["loss_behaviour_value"], expected)
    grads = _grads_by_group(loss, out["loss_behaviour_value"])
    for group, norms in grads.items():
        assert all((n > 0) == (group == "vb_net") for n in norms), group
    assert "loss_behaviour_value" not in MODIPLoss(*_models())(td).keys()


def test_sparse_reward_counts_subtasks_on_one_scale():
    """Kitchen-like reward: the number of subtasks solved (0..4). The reward head, the TD target
    and the planner's reward term (``world_model.reward``) all see it on the env's scale."""
    torch.manual_seed(0)
    solved = torch.arange(5)  # state i has i subtasks solved
    world_model = LatentWorldModel(
        5, 1, latent_dim=LATENT, enc_dim=MLP, mlp_dim=MLP, sparse_reward=True, reward_max=4
    )
    critic = Critic(LATENT, 1, mlp_dim=MLP)
    loss = MODIPLoss(world_model, critic, gamma=0.5)
    optim = torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(300):
        state = torch.randint(0, 5, (64, 1))
        obs = nn.functional.one_hot(state, 5).float()
        td = TensorDict(
            {
                "observation": obs,
                "action": torch.zeros(64, 1, 1),
                "next": {
                    "observation": obs,
                    "reward": solved[state].float().unsqueeze(-1),
                    "terminated": torch.ones(64, 1, 1, dtype=torch.bool),
                },
            },
            [64, 1],
        )
        out = loss(td)
        optim.zero_grad()
        MODIPLoss.total(out).backward()
        optim.step()
    # terminal steps: the TD target is the raw count, the same numbers the head regresses to
    torch.testing.assert_close(out["td_target"], td["next", "reward"].mean())
    with torch.no_grad():
        z = world_model.encode(nn.functional.one_hot(solved, 5).float())
        predicted = world_model.reward(z, torch.zeros(5, 1)).squeeze(-1)
        _, fused = world_model.next_and_reward(z, torch.zeros(5, 1))
    torch.testing.assert_close(predicted, solved.float(), atol=0.3, rtol=0)
    torch.testing.assert_close(fused.squeeze(-1), predicted)


def test_missing_keys_name_the_key_and_set_keys():
    """With mismatched keys each loss names the missing key and how to point it elsewhere
    (e.g. an actor reading "observation" where the loss reads "latent")."""
    bc = DiffusionBCLoss(_actor("gaussian"), reg_actor=_actor("gaussian"))
    with pytest.raises(KeyError, match=r"'latent'.*set_keys\(cond=<key>\)"):
        bc(_bc_batch().rename_key_("latent", "observation"))
    with pytest.raises(KeyError, match=r"'bc_latent'.*set_keys\(reg_cond=<key>\)"):
        bc(_bc_batch().exclude("bc_latent"))
    model = MODIPLoss(*_models())
    with pytest.raises(KeyError, match=r"\('next', 'terminated'\).*set_keys\(terminated=<key>\)"):
        model(_slice().exclude(("next", "terminated")))
    model.set_keys(terminated="term")
    td = _slice()
    td["next", "term"] = td["next", "terminated"]
    assert torch.isfinite(MODIPLoss.total(model(td)))


# ---------------------------------------------------------------- TD-MPC2's policy objective


class _ToyQ(nn.Module):
    """``Q(z, a) = -sum((a - target)^2) + z . w``: its best action is ``target`` everywhere."""

    def __init__(self, target: float = 0.3):
        super().__init__()
        self.target = nn.Parameter(torch.tensor(target))
        self.w = nn.Parameter(torch.linspace(-1.0, 1.0, LATENT))

    def q(self, z, a):
        return -((a - self.target) ** 2).sum(-1, keepdim=True) + (z * self.w).sum(-1, keepdim=True)


@pytest.mark.parametrize("chunk", [1, 2])
def test_tdmpc2_policy_gradient_reaches_only_the_actor(chunk):
    """The objective trains every actor parameter and nothing else: not the critic, not the
    world model the chunk's later steps are valued along, not the latents."""
    world_model, critic = _models()
    actor = make_gaussian_actor(LATENT, ACT, chunk=chunk, mlp_dim=MLP)
    loss = TDMPC2PolicyLoss(actor, critic, world_model=world_model)
    assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}
    td = TensorDict(latent=torch.randn(B, T, LATENT, requires_grad=True), batch_size=[B, T])
    out = loss(td)
    assert set(out.keys()) == set(loss.out_keys)
    out["loss_policy"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert all(p.grad is None for p in [*critic.parameters(), *world_model.parameters()])
    assert td["latent"].grad is None


def test_tdmpc2_policy_loss_by_hand():
    """The loss against TD-MPC2's update_pi written out on a [2, 3] batch: the scale updated on
    the first latents' Q, then -mean_t rho^t mean_B(alpha scaled_entropy + Q / S), with
    scaled_entropy in TD-MPC2's own form (-log_prob * entropy_scale)."""
    torch.manual_seed(0)
    policy = GaussianChunkPolicy(LATENT, ACT, chunk=1, mlp_dim=MLP)
    critic = _ToyQ()
    with torch.no_grad():
        critic.w.mul_(5.0)  # Q spread wider than 1 across the batch: the scale moves
    alpha, rho, tau = 0.5, 0.5, 0.25
    loss = TDMPC2PolicyLoss(policy, critic, entropy_coef=alpha, rho=rho, scale_tau=tau)
    z = torch.randn(2, 3, LATENT)
    torch.manual_seed(1)
    out = loss(TensorDict(latent=z, batch_size=[2, 3]))

    torch.manual_seed(1)
    with torch.no_grad():
        mean, log_std = policy._mean_log_std(z)
        eps = torch.randn(mean.shape)
        u = mean + eps * log_std.exp()
        a = torch.tanh(u)
        gauss = (-0.5 * eps**2 - log_std - 0.9189385175704956).sum(-1, keepdim=True)
        log_prob = gauss - torch.log(torch.relu(1 - a**2) + 1e-6).sum(-1, keepdim=True)
        scaled_entropy = -log_prob * (gauss * ACT) / (log_prob + 1e-8)  # TD-MPC2's pi()
        q = critic.q(z, a)  # [2, 3, 1]
        first = q[:, 0].flatten().sort().values  # two values: P5 and P95 interpolate them
        spread = (first[0] + 0.95 * (first[1] - first[0])) - (
            first[0] + 0.05 * (first[1] - first[0])
        )
        scale = 1 + tau * (max(spread.item(), 1.0) - 1)
        per_t = (alpha * scaled_entropy + q / scale).mean((0, 2))
        expected = -(per_t * torch.tensor([1.0, rho, rho**2])).mean()
    assert spread > 1
    torch.testing.assert_close(out["policy_scale"], torch.tensor(scale))
    torch.testing.assert_close(out["loss_policy"], expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out["policy_q"], q.mean())
    torch.testing.assert_close(out["policy_entropy"], -log_prob.mean(), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(
        out["policy_scaled_entropy"], scaled_entropy.mean(), rtol=1e-4, atol=1e-4
    )


def test_running_scale_percentile_update_by_hand():
    """S <- S + tau (max(P95 - P5, 1) - S), percentiles linearly interpolated; a non-finite
    batch leaves S; the value is a buffer of the state dict."""
    scale = RunningScale(tau=0.1)
    assert scale.value.item() == 1.0
    scale.update(torch.arange(21.0).reshape(21, 1))  # P5 = 1, P95 = 19
    torch.testing.assert_close(scale.value, torch.tensor([1 + 0.1 * (18 - 1)]))
    scale.update(torch.tensor([[0.0], [10.0]]))  # P5 = 0.5, P95 = 9.5: range 9
    expected = 2.7 + 0.1 * (9 - 2.7)
    torch.testing.assert_close(scale.value, torch.tensor([expected]))
    scale.update(torch.tensor([[0.0], [0.4]]))  # range below 1: clamped to 1
    expected = expected + 0.1 * (1 - expected)
    torch.testing.assert_close(scale.value, torch.tensor([expected]))
    scale.update(torch.tensor([[0.0], [float("nan")]]))
    torch.testing.assert_close(scale.value, torch.tensor([expected]))
    torch.testing.assert_close(scale(torch.tensor([3.0])), torch.tensor([3.0 / expected]))
    restored = RunningScale()
    restored.load_state_dict(scale.state_dict())
    torch.testing.assert_close(restored.value, scale.value)


def test_tdmpc2_policy_fit_moves_the_mean_to_the_best_action():
    """A short fit against Q = -(a - 0.3)^2 brings the Gaussian's tanh(mean) to 0.3."""
    torch.manual_seed(0)
    policy = GaussianChunkPolicy(LATENT, 1, chunk=1, mlp_dim=MLP)
    loss = TDMPC2PolicyLoss(policy, _ToyQ(0.3))
    z = torch.randn(64, LATENT)
    td = TensorDict(latent=z, batch_size=[64])
    before = policy.deterministic_chunks(z)
    assert (before - 0.3).abs().mean() > 0.2
    optim = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(300):
        optim.zero_grad()
        loss(td)["loss_policy"].backward()
        optim.step()
    after = policy.deterministic_chunks(z)
    assert (after - 0.3).abs().max() < 0.05


def test_tdmpc2_policy_needs_a_reparameterised_policy_and_a_model_for_chunks():
    critic = Critic(LATENT, ACT, mlp_dim=MLP)
    with pytest.raises(TypeError, match="rsample_chunks"):
        TDMPC2PolicyLoss(_actor("diffusion"), critic)
    with pytest.raises(ValueError, match="world_model"):
        TDMPC2PolicyLoss(make_gaussian_actor(LATENT, ACT, chunk=2, mlp_dim=MLP), critic)


def test_tdmpc2_policy_set_keys_and_missing_key():
    loss = TDMPC2PolicyLoss(make_gaussian_actor(LATENT, ACT, chunk=1, mlp_dim=MLP), _ToyQ())
    loss.set_keys(latent="z")
    assert loss.in_keys == ["z"]
    with pytest.raises(KeyError, match=r"'z'.*set_keys\(latent=<key>\)"):
        loss(TensorDict(latent=torch.randn(B, LATENT), batch_size=[B]))
    out = loss(TensorDict(z=torch.randn(B, LATENT), batch_size=[B]))
    assert torch.isfinite(out["loss_policy"])
