"""Tests for torchrl_modip.modules: world model, critic, diffusion and Gaussian chunk policies."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictSequential, set_interaction_type

from torchrl_modip.modules import (
    POLICY_COND_KEY,
    Critic,
    DiffusionChunkPolicy,
    GaussianChunkPolicy,
    LatentWorldModel,
    PolicyCondition,
    get_chunk_policy,
    make_chunk_actor,
    make_diffusion_actor,
    make_gaussian_actor,
    make_policy_condition,
    squaredcos_cap_v2_betas,
)

OBS, ACT, LAT = 11, 3, 50


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _simplex_sums(z, group=5):
    return z.unflatten(-1, (-1, group)).sum(-1)


# ----------------------------------------------------------------------------- world model
@pytest.mark.parametrize("sparse", [False, True])
def test_world_model_shapes_and_heads(sparse):
    wm = LatentWorldModel(OBS, ACT, sparse_reward=sparse)
    assert (wm.obs_dim, wm.action_dim, wm.latent_dim, wm.sparse_reward) == (OBS, ACT, LAT, sparse)
    obs, a = torch.randn(4, 2, OBS), torch.rand(4, 2, ACT) * 2 - 1
    z = wm.encode(obs)
    assert z.shape == (4, 2, LAT)
    torch.testing.assert_close(_simplex_sums(z), torch.ones(4, 2, 10))
    z1 = wm.next(z, a)
    torch.testing.assert_close(_simplex_sums(z1), torch.ones(4, 2, 10))
    logits, r = wm.reward_logits(z, a), wm.reward(z, a)
    assert logits.shape == r.shape == (4, 2, 1)
    assert torch.count_nonzero(logits) == 0  # zero-initialised reward head
    torch.testing.assert_close(r, torch.full_like(r, 0.5 if sparse else 0.0))
    z1b, rb = wm.next_and_reward(z, a)
    torch.testing.assert_close(z1b, z1)
    torch.testing.assert_close(rb, r)


def test_world_model_sparse_reward_is_sigmoid():
    wm = LatentWorldModel(OBS, ACT, sparse_reward=True)
    torch.nn.init.normal_(wm.reward_head[-1].weight)
    z, a = wm.encode(torch.randn(8, OBS)), torch.zeros(8, ACT)
    torch.testing.assert_close(wm.reward(z, a), wm.reward_logits(z, a).sigmoid())


def test_world_model_in_tensordict_sequential():
    wm, critic = LatentWorldModel(OBS, ACT), Critic(LAT, ACT)
    assert wm.in_keys == ["observation"] and wm.out_keys == ["latent"]
    td = TensorDict(observation=torch.randn(5, OBS), action=torch.zeros(5, ACT), batch_size=[5])
    out = TensorDictSequential(wm, critic)(td.clone())
    torch.testing.assert_close(out["latent"], wm.encode(td["observation"]))
    assert out["state_action_value"].shape == out["state_value"].shape == (5, 1)
    actor = make_gaussian_actor(LAT, ACT, chunk=2, mlp_dim=32, in_key="latent")
    out = TensorDictSequential(wm, actor)(td.exclude("action"))
    assert out["action_chunk"].shape == (5, 2, ACT)


# ----------------------------------------------------------------------------- critic
def test_critic_shapes_zero_init_and_reduction():
    critic = Critic(LAT, ACT)
    assert len(critic.v_nets) == len(critic.a_nets) == 2
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in critic.modules())
    z, a = torch.randn(6, 4, LAT), torch.randn(6, 4, ACT)
    assert critic.q(z, a).shape == (6, 4, 1)
    assert critic.v(z).shape == critic.advantage(z, a).shape == (2, 6, 4, 1)
    for out in (critic.q(z, a), critic.v(z), critic.advantage(z, a), critic.value(z)):
        assert torch.count_nonzero(out) == 0
    for head in (critic.q_net, *critic.v_nets, *critic.a_nets):
        torch.nn.init.normal_(head[-1].weight)
    v = critic.v(z)
    torch.testing.assert_close(critic.value(z), v.min(0).values)
    critic.value_reduce = "mean"
    torch.testing.assert_close(critic.value(z), v.mean(0))
    with pytest.raises(ValueError):
        Critic(LAT, ACT, value_reduce="max")


def test_critic_gradients_reach_every_head():
    critic = Critic(LAT, ACT, mlp_dim=32)
    z, a = torch.randn(8, LAT), torch.randn(8, ACT)
    (critic.q(z, a).sum() + critic.v(z).sum() + critic.advantage(z, a).sum()).backward()
    for head in (critic.q_net, *critic.v_nets, *critic.a_nets):
        assert head[-1].weight.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- diffusion
@pytest.mark.parametrize("steps", [1, 5, 20, 100])
def test_schedule_matches_squaredcos_cap_v2(steps):
    def abar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    ref = [min(1 - abar((i + 1) / steps) / abar(i / steps), 0.999) for i in range(steps)]
    torch.testing.assert_close(
        squaredcos_cap_v2_betas(steps), torch.tensor(ref, dtype=torch.float64), atol=1e-6, rtol=0
    )
    policy = DiffusionChunkPolicy(2, 1, denoising_steps=steps, hidden=8, blocks=1, emb_dim=8)
    torch.testing.assert_close(
        policy.betas, torch.tensor(ref, dtype=torch.float32), atol=1e-6, rtol=0
    )


def _small_dp(**kw):
    return DiffusionChunkPolicy(7, ACT, chunk=4, hidden=32, blocks=2, emb_dim=16, **kw)


def test_diffusion_sample_chunks_batched_bounded_and_eval():
    policy = _small_dp()
    calls = []
    policy.denoiser.register_forward_hook(lambda mod, inp, out: calls.append(inp[0].shape[0]))
    policy.train()
    chunks = policy.sample_chunks(torch.randn(5, 7), 24)
    assert chunks.shape == (5, 24, 4, ACT)
    assert chunks.abs().max() <= 1.0
    assert calls == [5 * 24] * policy.denoising_steps  # K network calls, all samples at once
    assert policy.training and not chunks.requires_grad  # train flag restored, no graph kept
    assert policy.sample_chunks(torch.randn(7), 3).shape == (3, 4, ACT)
    gen = torch.Generator().manual_seed(3)
    first = policy.sample_chunks(torch.ones(2, 7), 4, generator=gen)
    again = policy.sample_chunks(torch.ones(2, 7), 4, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(first, again)
    assert not torch.allclose(first[:, 0], first[:, 1])  # distinct samples per state


def test_diffusion_bc_loss_trains_denoiser():
    policy = _small_dp(dropout=0.0)
    cond, chunk = torch.randn(16, 7), torch.rand(16, 4, ACT) * 2 - 1
    loss = policy.bc_loss(cond, chunk)
    assert loss.ndim == 0
    assert policy.bc_loss(cond, chunk, reduction="none").shape == (16,)
    loss.backward()
    assert all(p.grad is not None for p in policy.parameters())


def test_diffusion_follows_a_condition_that_varies_little():
    """A SimNorm latent varies by a few hundredths across states (~0.07 per dim on scripted
    Lift): the DP must still act on it. Without the condition's standardisation it did not."""
    torch.manual_seed(0)
    dp = DiffusionChunkPolicy(8, 1, chunk=1, hidden=32, blocks=1, emb_dim=16, dropout=0.0)
    opt = torch.optim.Adam(dp.parameters(), lr=3e-4)
    for _ in range(300):
        sign = torch.randint(2, (64, 1)) * 2.0 - 1
        cond = 0.2 + 0.02 * sign.expand(64, 8)  # +-0.02 around a 5-simplex's mean
        loss = dp.bc_loss(cond, 0.8 * sign[:, :, None])
        opt.zero_grad()
        loss.backward()
        opt.step()
    sign = torch.tensor([[-1.0], [1.0]]).repeat(50, 1)
    samples = dp.sample_chunks(0.2 + 0.02 * sign.expand(100, 8), 4).flatten(1)
    assert ((samples > 0) == (sign > 0)).float().mean() > 0.95  # 0.75 unstandardised


def test_diffusion_loads_checkpoints_from_before_cond_norm():
    dp = _small_dp()
    dp.bc_loss(torch.randn(16, 7) + 3, torch.rand(16, 4, ACT))  # moves the running statistics
    fresh = _small_dp()
    fresh.load_state_dict(dp.state_dict())
    torch.testing.assert_close(fresh.cond_norm.running_mean, dp.cond_norm.running_mean)
    legacy = {k: v for k, v in dp.state_dict().items() if not k.startswith("cond_norm.")}
    old = _small_dp()
    old.load_state_dict(legacy)  # strict: no missing keys
    assert isinstance(old.cond_norm, torch.nn.Identity)  # trained on the raw condition
    assert "cond_norm.running_mean" not in old.state_dict()


# ----------------------------------------------------------------------------- actors
SMALL_ACTORS = [
    (make_diffusion_actor, {"hidden": 32, "blocks": 1, "emb_dim": 16}),
    (make_gaussian_actor, {"mlp_dim": 32}),
]


@pytest.mark.parametrize("factory,kwargs", SMALL_ACTORS)
def test_actor_interface(factory, kwargs):
    actor = factory(OBS, ACT, chunk=4, **kwargs)
    policy = get_chunk_policy(actor)
    assert get_chunk_policy(policy) is policy
    assert (policy.cond_dim, policy.action_dim, policy.chunk) == (OBS, ACT, 4)
    assert {id(p) for p in policy.parameters()} <= {id(p) for p in actor.parameters()}
    td = TensorDict(observation=torch.randn(6, OBS), batch_size=[6])
    out = actor(td.clone())
    assert out["action"].shape == (6, *actor.spec["action"].shape)
    assert out["action_chunk"].shape == (6, *actor.spec["action_chunk"].shape) == (6, 4, ACT)
    torch.testing.assert_close(out["action"], out["action_chunk"][:, 0])
    assert actor.spec["action_chunk"].is_in(out["action_chunk"][0])
    assert out["action_chunk"].abs().max() <= 1.0
    assert actor(TensorDict(observation=torch.randn(OBS)))["action_chunk"].shape == (4, ACT)
    with set_interaction_type(InteractionType.DETERMINISTIC):  # repeatable under one seed
        torch.manual_seed(5)
        d1 = actor(td.clone())
        torch.manual_seed(5)
        d2 = actor(td.clone())
    torch.testing.assert_close(d1["action_chunk"], d2["action_chunk"])
    with set_interaction_type(InteractionType.RANDOM):
        r1, r2 = actor(td.clone()), actor(td.clone())
    assert not torch.allclose(r1["action_chunk"], r2["action_chunk"])
    with pytest.raises(NotImplementedError, match="log-probability"):
        actor.get_dist(td.clone()).log_prob(out["action_chunk"])


@pytest.mark.parametrize("factory,kwargs", SMALL_ACTORS)
def test_actor_without_its_condition_key_names_it(factory, kwargs):
    """An actor reading ``"observation"`` fed a TD with ``"latent"`` only says so."""
    actor = factory(LAT, ACT, **kwargs)
    td = TensorDict(latent=torch.randn(2, LAT), batch_size=[2])
    for call in (actor, actor.get_dist):
        with pytest.raises(KeyError, match=r"'observation'.*latent.*in_key="):
            call(td.clone())


def test_get_chunk_policy_rejects_other_modules():
    with pytest.raises(TypeError):
        get_chunk_policy(Critic(LAT, ACT, mlp_dim=8))


# ----------------------------------------------------------------------------- multimodality
def _fit(policy, steps=600):
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(steps):
        chunk = torch.where(torch.rand(256, 1, 1) < 0.5, -0.8, 0.8)  # two modes, one state
        loss = policy.bc_loss(torch.ones(256, 1), chunk)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy.sample_chunks(torch.ones(1, 1), 2000).flatten()


def test_diffusion_deterministic_readout_is_a_draw_from_the_policy():
    """The evaluation's readout of a DP is a sample (seeded by the caller), not one fixed noise
    vector (a different deterministic policy per vector) nor the noise-free chain."""
    torch.manual_seed(0)
    dp = DiffusionChunkPolicy(1, 1, chunk=1, hidden=64, blocks=2, emb_dim=16, dropout=0.0)
    opt = torch.optim.Adam(dp.parameters(), lr=3e-3)
    for _ in range(600):
        loss = dp.bc_loss(torch.ones(256, 1), 0.4 + 0.2 * torch.randn(256, 1, 1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    reads = []
    for seed in range(300):
        torch.manual_seed(seed)
        reads.append(dp.deterministic_chunks(torch.ones(1)).item())
    reads = torch.tensor(reads)
    # the data's N(0.4, 0.2²); 5 DDPM steps draw it narrower (0.12), a fixed noise vector gives 0
    assert abs(reads.mean() - 0.4) < 0.06 and 0.08 < reads.std() < 0.3
    torch.manual_seed(7)
    again = dp.deterministic_chunks(torch.ones(1))
    assert again.item() == reads[7].item()
    # The actor's DETERMINISTIC read-out is one sample: the same draw as RANDOM's, not a second
    # chain (tensordict reads ``deterministic_sample`` twice).
    actor, td = make_chunk_actor(dp, in_key="cond"), TensorDict(cond=torch.ones(3, 1))
    calls = []
    dp.denoiser.register_forward_hook(lambda *_: calls.append(1))
    chunks = {}
    for kind in (InteractionType.DETERMINISTIC, InteractionType.RANDOM):
        torch.manual_seed(11)
        with set_interaction_type(kind):
            chunks[kind] = actor(td.clone())["action_chunk"]
    assert len(calls) == 2 * dp.denoising_steps
    torch.testing.assert_close(*chunks.values())
    # ``deterministic_draws = n``: the mean of the n chunks sample_chunks draws from that RNG state
    # (evaluate ... draws=n), far narrower across seeds than one draw.
    dp.deterministic_draws = 64
    torch.manual_seed(3)
    drawn = dp.sample_chunks(torch.ones(1), 64)
    torch.manual_seed(3)
    torch.testing.assert_close(dp.deterministic_chunks(torch.ones(1)), drawn.mean(-3))
    means = []
    for seed in range(30):
        torch.manual_seed(seed)
        means.append(dp.deterministic_chunks(torch.ones(1)).item())
    assert abs(sum(means) / 30 - 0.4) < 0.06 and torch.tensor(means).std() < reads.std() / 4


def test_diffusion_covers_both_modes_gaussian_collapses():
    dp = DiffusionChunkPolicy(1, 1, chunk=1, hidden=64, blocks=2, emb_dim=16, dropout=0.0)
    samples = _fit(dp)
    assert (samples > 0.6).float().mean() > 0.25 and (samples < -0.6).float().mean() > 0.25
    assert (samples.abs() < 0.4).float().mean() < 0.15
    gp = GaussianChunkPolicy(1, 1, chunk=1, mlp_dim=64)
    samples = _fit(gp)
    assert gp.deterministic_chunks(torch.ones(1, 1)).abs().item() < 0.3  # mode between the two
    assert (samples.abs() < 0.4).float().mean() > 0.2  # and a lot of mass in the gap


def _fit_switch(nll_beta: float) -> tuple[float, float]:
    """Clone a state-dependent ±1 action (a gripper: closed on ~31 % of states) beside a
    precise continuous one; the share of closed and open states whose ``tanh(μ)`` has the
    right sign."""
    torch.manual_seed(0)
    gp = GaussianChunkPolicy(4, 2, chunk=1, mlp_dim=64, nll_beta=nll_beta)
    opt = torch.optim.Adam(gp.parameters(), lr=3e-4)
    for _ in range(600):
        x = torch.randn(256, 4)
        closed = (x[:, 0] > 0.5).float() * 2 - 1
        chunk = torch.stack([(0.5 * x[:, 1]).tanh() + 0.02 * torch.randn(256), closed], -1)
        loss = gp.bc_loss(x, chunk[:, None])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(gp.parameters(), 10.0)
        opt.step()
    x = torch.randn(2000, 4)
    closed, grip = x[:, 0] > 0.5, gp.deterministic_chunks(x)[:, 0, 1]
    return (grip[closed] > 0).float().mean().item(), (grip[~closed] < 0).float().mean().item()


def test_gaussian_bc_clones_a_saturated_switch():
    """The default β-NLL learns where the switch closes; the plain NLL (β = 0) raises σ on the
    closing states instead and keeps the majority's sign (the Lift gripper failure)."""
    assert min(_fit_switch(GaussianChunkPolicy(1, 1).nll_beta)) > 0.95
    closed_right, open_right = _fit_switch(0.0)
    assert closed_right < 0.5 and open_right > 0.95


def test_world_model_and_critic_name_a_missing_key():
    world_model = LatentWorldModel(5, 2, latent_dim=10, enc_dim=8, mlp_dim=8)
    critic = Critic(10, 2, mlp_dim=8)
    with pytest.raises(KeyError, match=r"'observation'.*keys: obs\b.*in_keys"):
        world_model(TensorDict(obs=torch.randn(3, 5), batch_size=[3]))
    with pytest.raises(KeyError, match=r"'action'.*keys: latent.*in_keys"):
        critic(TensorDict(latent=torch.randn(3, 10), batch_size=[3]))


# ----------------------------------------------------------------------------- policy condition
def test_policy_condition_modes():
    """``latent`` passes z through; ``latent+observation`` is ``[z, s]`` and cannot be built
    without ``s``; in a TensorDictSequential it feeds an actor reading ``policy_cond``."""
    z, s = torch.randn(5, LAT), torch.randn(5, OBS)
    latent = PolicyCondition("latent")
    assert latent(z) is z and latent.dim(LAT, OBS) == LAT and not latent.reads_observation
    both = PolicyCondition("latent+observation")
    assert torch.equal(both(z, s), torch.cat([z, s], -1)) and both.dim(LAT, OBS) == LAT + OBS
    with pytest.raises(ValueError, match="needs the observation"):
        both(z)
    with pytest.raises(ValueError, match="condition must be one of"):
        PolicyCondition("observation")
    assert make_policy_condition("latent").in_keys == ["latent"]
    world_model = LatentWorldModel(OBS, ACT, latent_dim=LAT)
    actor = make_diffusion_actor(LAT + OBS, ACT, in_key=POLICY_COND_KEY, hidden=32, blocks=1)
    policy = TensorDictSequential(world_model, make_policy_condition(both.mode), actor)
    out = policy(TensorDict(observation=s, batch_size=[5]))
    assert torch.equal(out[POLICY_COND_KEY][:, LAT:], s) and out["action"].shape == (5, ACT)
