"""The diffusion-policy peers: the DDIM map from noise to chunks
(``DiffusionChunkPolicy.sample_chunks_from_noise``), DSRL (``torchrl_modip.baselines.dsrl``:
SAC over a frozen DP's noise) and PA-RL (``torchrl_modip.baselines.parl``: critic-ranked,
gradient-refined DP samples distilled into the DP), on a one-step bandit (a gymnasium env
through TorchRL's ``GymWrapper``) whose best action is 0.6."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from test_baselines import one_thread  # noqa: F401  (autouse: one thread, the machine is shared)
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_modip.baselines import TRANSITION_KEYS, make_replay_buffer
from torchrl_modip.baselines.dsrl import DSRLAgent, DSRLConfig
from torchrl_modip.baselines.parl import PARLAgent, PARLConfig
from torchrl_modip.baselines.pretrained import PretrainedDP
from torchrl_modip.modules import DiffusionChunkPolicy, PolicyCondition

BEST = 0.6


class Bandit(gym.Env):
    """One-step episodes: a context in [-1, 1] that does not matter, reward ``-(a - 0.6)²``."""

    observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, (1,)).astype(np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), float(-((action[0] - BEST) ** 2)), True, False, {}


def _bandit_transitions(n: int) -> TensorDict:
    obs, action = torch.rand(n, 1) * 2 - 1, torch.rand(n, 1) * 2 - 1
    flag = torch.ones(n, 1, dtype=torch.bool)
    next_ = {"observation": obs, "reward": -((action - BEST) ** 2)}
    next_.update(terminated=flag, truncated=~flag, done=flag)
    return TensorDict(observation=obs, action=action, next=next_, batch_size=[n])


def _fit(dp: DiffusionChunkPolicy, target, steps: int = 400) -> DiffusionChunkPolicy:
    """Behaviour-clone ``dp`` on chunks ``target(n)`` ``[n, H, A]`` (random 1-dim conditions)."""
    optimizer = torch.optim.Adam(dp.parameters(), lr=3e-3)
    for _ in range(steps):
        loss = dp.bc_loss(torch.rand(256, 1) * 2 - 1, target(256))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return dp


def _dp(chunk: int = 1) -> DiffusionChunkPolicy:
    return DiffusionChunkPolicy(
        1, 1, chunk=chunk, denoising_steps=5, hidden=32, blocks=1, dropout=0.0, emb_dim=16
    )


@pytest.fixture(scope="module")
def uniform_dp() -> DiffusionChunkPolicy:
    """A DP cloned on uniform actions: its samples spread over [-1, 1], mean about 0."""
    torch.manual_seed(0)
    return _fit(_dp(chunk=2), lambda n: torch.rand(n, 2, 1) * 2 - 1)


def test_ddim_is_deterministic_in_the_noise_and_lands_on_the_trained_point():
    torch.manual_seed(0)
    point = torch.tensor([[0.3], [-0.6]])
    dp = _fit(_dp(chunk=2), lambda n: point.expand(n, 2, 1))
    cond, noise = torch.rand(64, 1) * 2 - 1, torch.randn(64, 2)
    chunks = dp.sample_chunks_from_noise(cond, noise)
    assert chunks.shape == (64, 2, 1)
    assert torch.equal(chunks, dp.sample_chunks_from_noise(cond, noise))  # no hidden RNG
    assert not torch.equal(chunks, dp.sample_chunks_from_noise(cond, torch.randn(64, 2)))
    for steps in (None, 3):  # any noise maps to the one trained chunk, as DDPM sampling does
        assert (dp.sample_chunks_from_noise(cond, noise, steps) - point).abs().max() < 0.1
    assert (dp.sample_chunks(cond, 4) - point).abs().mean() < 0.05  # DDPM: noisy steps
    # One DDIM step from k = K-1 is the clipped x̂₀ of the trained ε-network at that step.
    k = dp.denoising_steps - 1
    with torch.no_grad():
        eps = dp.eval().epsilon(noise, torch.full((1,), k), cond)
    x0 = ((noise - dp.sqrt_one_minus_abar[k] * eps) / dp.sqrt_abar[k]).clamp(-1, 1)
    torch.testing.assert_close(dp.sample_chunks_from_noise(cond, noise, 1), x0.view(64, 2, 1))
    with pytest.raises(ValueError, match="steps"):
        dp.sample_chunks_from_noise(cond, noise, 6)


def _mean_reward(env, policy) -> float:
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        env.set_seed(1)
        return env.rollout(200, policy, break_when_any_done=False)["next", "reward"].mean().item()


def test_dsrl_noise_actor_raises_the_return_of_a_frozen_dp():
    torch.manual_seed(0)
    dp = _fit(_dp(), lambda n: torch.rand(n, 1, 1) * 2 - 1)
    pretrained = PretrainedDP(dp, nn.Identity(), PolicyCondition("latent"))
    weights = {k: v.clone() for k, v in dp.state_dict().items()}
    config = DSRLConfig(init_from="test", hidden=(32, 32), batch_size=64, lr=3e-3, utd=1)
    agent = DSRLAgent(1, pretrained.noise_dim, config, dp=pretrained)
    env = TransformedEnv(GymWrapper(Bandit()), agent.noise_transform())
    assert env.action_spec.shape == (1,)  # the agent acts in the noise box [-1, 1]^{H·A}
    samples = dp.sample_chunks(torch.rand(2000, 1) * 2 - 1, 1).flatten()
    bc = (-((samples - BEST) ** 2)).mean().item()  # the DP sampled from N(0, I), about -0.5
    online = make_replay_buffer(400, None)
    collector = Collector(
        env,
        agent.actor,
        frames_per_batch=10,
        total_frames=400,
        init_random_frames=100,
        auto_register_policy_transforms=False,
    )
    for batch in collector:
        online.extend(batch.reshape(-1).select(*TRANSITION_KEYS))
        if len(online) >= 100:
            for _ in range(batch.numel()):
                agent.learn(None, online)
    collector.shutdown()
    steered = _mean_reward(env, agent.eval_policy)
    assert bc < -0.3 and steered > -0.05  # the same frozen DP, steered to the best action
    assert all(torch.equal(weights[k], v) for k, v in dp.state_dict().items())


def _parl_agent(dp: DiffusionChunkPolicy, **overrides) -> PARLAgent:
    settings = dict(init_from="test", hidden=(32, 32), batch_size=64, distill_batch=64, utd=2)
    settings.update(lr=3e-3, dp_lr=1e-3, refine_lr=0.1)
    settings.update(overrides)
    pretrained = PretrainedDP(dp, nn.Identity(), PolicyCondition("latent"))
    return PARLAgent(1, 1, PARLConfig(**settings), sparse=False, dp=pretrained)


def _bandit_buffers():
    buffers = [make_replay_buffer(512, None) for _ in range(2)]
    for buffer in buffers:  # offline and online halves alike
        buffer.extend(_bandit_transitions(512))
    return buffers


def test_parl_refinement_raises_q_of_the_chosen_action(uniform_dp):
    torch.manual_seed(0)
    dp = _fit(_dp(chunk=2), lambda n: torch.rand(n, 2, 1) * 2 - 1, steps=1)
    dp.load_state_dict(uniform_dp.state_dict())
    agent = _parl_agent(dp, dp_lr=0.0)  # the critic learns, the DP stays uniform
    buffers = _bandit_buffers()
    for _ in range(80):
        agent.learn(*buffers)
    obs = torch.rand(256, 1) * 2 - 1
    target, q_sampled, q_chosen = agent.improve(obs)
    assert target.shape == (256, 2, 1) and target.abs().max() <= 1.0
    assert (q_chosen >= q_sampled).all() and (q_chosen - q_sampled).mean() > 1e-3
    # Without refinement the pick is the best plain sample; with it, nearer the best action.
    unrefined = _parl_agent(dp, refine_steps=0)
    unrefined.critic.load_state_dict(agent.critic.state_dict())
    plain, q_plain, q_plain_chosen = unrefined.improve(obs)
    torch.testing.assert_close(q_plain_chosen, q_plain)
    gap = (target[:, 0] - BEST).abs().mean()
    assert gap < 0.7 * (plain[:, 0] - BEST).abs().mean()


def test_parl_distillation_moves_the_dp_toward_the_chosen_targets(uniform_dp):
    torch.manual_seed(0)
    dp = _fit(_dp(chunk=2), lambda n: torch.rand(n, 2, 1) * 2 - 1, steps=1)
    dp.load_state_dict(uniform_dp.state_dict())
    agent = _parl_agent(dp)
    buffers = _bandit_buffers()

    def first_action_mean() -> float:
        return dp.sample_chunks(torch.rand(500, 1) * 2 - 1, 1)[..., 0, 0].mean().item()

    before = first_action_mean()
    for _ in range(150):
        out = agent.learn(*buffers)
    assert abs(before) < 0.15 and abs(first_action_mean() - BEST) < 0.15
    assert set(out.keys()) == set(agent.loss_names)
    # A checkpoint restores the trained DP on the DP the run began from, and no other.
    start = _dp(chunk=2)
    start.load_state_dict(uniform_dp.state_dict())
    restored = PARLAgent.from_state_dict(
        agent.state_dict(), dp=PretrainedDP(start, nn.Identity(), PolicyCondition("latent"))
    )
    trained, loaded = dp.state_dict(), restored.dp.dp.state_dict()
    assert all(torch.equal(trained[k], loaded[k]) for k in trained)
    with pytest.raises(ValueError, match="another DP"):
        PARLAgent.from_state_dict(
            agent.state_dict(), dp=PretrainedDP(_dp(chunk=2), nn.Identity(), PolicyCondition())
        )
