"""Batched evaluation (``training.evaluation``): N envs stepped together, one policy call per step.

The envs are real hopper envs. A policy whose rows do not depend on each other (elementwise ops:
no matmul whose rounding could depend on the batch size) and that carries a state through a
primer, as the planner carries its warm start, must give the same episodes on one env and on N;
the real DP-guided planner must give repeatable numbers and start every episode cold.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical, Unbounded
from torchrl.envs import TensorDictPrimer, Transform

from torchrl_modip.envs import make_env
from torchrl_modip.evaluate import parse_args
from torchrl_modip.train import compose
from torchrl_modip.training import ConfigError, TrainConfig
from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.evaluation import MAX_EVAL_ENVS, EvalEnvs, eval_num_envs, evaluate

# Hopper episodes under _carry_policy last 27 to 42 steps on reset seeds 0-5: with this cap some
# end by falling (terminated) and some are truncated here.
MAX_STEPS = 35


class _Carry(torch.nn.Module):
    """Acts from the observation and a memory of its own actions (elementwise)."""

    def forward(self, observation: torch.Tensor, memory: torch.Tensor):
        action = torch.tanh(0.1 * observation[..., 8:11] + memory)
        return action, 0.8 * memory + 0.1 * action


def _carry_policy() -> TensorDictModule:
    return TensorDictModule(_Carry(), ["observation", "memory"], ["action", "memory"])


class _ForwardSuccess(Transform):
    """``"success"``: the hopper moved forward faster than 0.02 m/s at this step (x velocity,
    observation entry 5); one of the episodes above does."""

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        return next_tensordict.set("success", next_tensordict["observation"][..., 5:6] > 0.02)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return tensordict_reset.set("success", torch.zeros(1, dtype=torch.bool))

    def transform_observation_spec(self, observation_spec):
        observation_spec["success"] = Categorical(2, shape=(1,), dtype=torch.bool)
        return observation_spec


def _carry_env():
    """Hopper with the policy's memory zeroed at every reset (a primer, as the planner's)."""
    env = make_env("hopper").append_transform(TensorDictPrimer(memory=Unbounded((3,))))
    return env.append_transform(_ForwardSuccess())


def _run(num_envs: int, episodes: int = 6):
    envs = EvalEnvs(_carry_env, num_envs).get(episodes)
    assert len(envs) == num_envs
    return evaluate(_carry_policy(), envs, episodes, sparse=True, max_steps=MAX_STEPS, seed=0)


def test_batched_episodes_equal_sequential_ones():
    """Each episode keeps its reset seed, its own carried state and its own accounting whatever
    runs beside it: 6 envs at once, and 4 envs that take up the remaining episodes as theirs end
    (a fresh reset zeroes the memory), give the sequential episodes; the episodes differ in
    length, in how they end and in success."""
    sequential = _run(1)
    assert len(set(sequential.lengths)) > 2
    assert MAX_STEPS in sequential.lengths and min(sequential.lengths) < MAX_STEPS
    assert any(sequential.successes) and not all(sequential.successes)
    for num_envs in (6, 4):
        assert _run(num_envs) == sequential
    assert _run(6).summary() == sequential.summary()


def _tiny_planner():
    cfg = TrainConfig.from_dict(compose(["preset=smoke", "progress=false"]))
    agent = MODIPAgent(cfg, obs_dim=11, action_dim=3).eval()
    for module in agent.modules():  # untrained output layers are zero: every candidate ties
        if isinstance(module, torch.nn.Linear):
            torch.nn.init.normal_(module.weight, std=0.3)
    return agent.planner(cfg.planner, exploration_std=0.0)


class _Recorder:
    """The policy, keeping the warm start each call was given and the plans it returned."""

    def __init__(self, policy):
        self.policy, self.given, self.planned = policy, [], []

    def __call__(self, tensordict):
        self.given.append(tensordict["planner_mean"].clone())
        out = self.policy(tensordict)
        self.planned.append(out["planner_mean"].clone())
        return out


def test_batched_planner_is_repeatable_and_starts_episodes_cold():
    """The real planner on 2 envs over 3 episodes: the same call twice gives the same numbers
    and leaves torch's global RNG where it was; another seed gives others. Each episode's first
    plan starts from a zero warm start (one zero row per episode: the env that takes up the third
    episode was reset), every later plan from its env's previous plan."""
    torch.manual_seed(0)
    planner = _tiny_planner()
    envs = EvalEnvs(lambda: make_env("hopper").append_transform(planner.make_primer()), 2)

    def run(seed: int, policy=planner):
        return evaluate(policy, envs.get(3), 3, sparse=False, max_steps=12, seed=seed)

    recorder = _Recorder(planner)
    torch.manual_seed(1)
    first = run(5, recorder)
    after = torch.rand(1)
    torch.manual_seed(1)
    again = run(5)
    assert first == again and torch.equal(torch.rand(1), after)
    assert run(6).returns != first.returns
    given = torch.cat(recorder.given)  # one row per env step: finished envs are not planned
    assert given.shape[0] == sum(first.lengths)
    assert int((given == 0).flatten(1).all(1).sum()) == 3
    for given, planned in zip(recorder.given[1:], recorder.planned):
        plans = set(map(tuple, planned.flatten(1).tolist()))
        assert all(not row.any() or tuple(row.flatten().tolist()) in plans for row in given)
    envs.close()


def test_num_envs_default_bound_and_errors():
    assert eval_num_envs(None, 10) == 10 and eval_num_envs(None, 50) == MAX_EVAL_ENVS
    assert eval_num_envs(1, 10) == 1 and eval_num_envs(32, 5) == 5
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        EvalEnvs(_carry_env, 0)
    with pytest.raises(ConfigError, match="eval.num_envs: must be > 0"):
        TrainConfig.from_dict({"eval": {"num_envs": 0}})
    assert TrainConfig.from_dict({"eval": {"num_envs": 4}}).eval.num_envs == 4
    assert parse_args(["checkpoint=x.pt", "num_envs=3"])["num_envs"] == 3
    with pytest.raises(ValueError, match="num_envs"):
        parse_args(["checkpoint=x.pt", "num_envs=0"])
