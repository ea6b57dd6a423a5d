"""SAC from TorchRL parts (``torchrl_modip.baselines``), its training entry point
``python -m torchrl_modip.behaviour`` (threshold snapshots, resume) and datasets recorded with it
by ``python -m torchrl_modip.collect policy=sac:<checkpoint>``."""

from __future__ import annotations

import csv
import shutil
import signal

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_modip import behaviour
from torchrl_modip.baselines import SACAgent, SACConfig
from torchrl_modip.collect import main as collect_main
from torchrl_modip.data.loaders import check_dataset_matches_env, load_minari
from torchrl_modip.envs import make_env
from torchrl_modip.runtime import RunStopped
from torchrl_modip.training.checkpoint import load_checkpoint, save_checkpoint
from torchrl_modip.training.recording import (
    collect,
    collect_replay,
    load_sac_policy,
    replay_transitions,
)


@pytest.fixture(autouse=True)
def one_thread():
    """SAC's small matmuls run fastest on one thread, and the machine is shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


TINY = ["hidden=[32,32]", "batch_size=32", "warmup=100", "eval_every=100", "eval_episodes=1"]


def _bandit(n: int) -> TensorDict:
    """One-step episodes whose best action is ``0.5 * observation[0]``."""
    obs = torch.rand(n, 2) * 2 - 1
    action = torch.rand(n, 1) * 2 - 1
    flag = torch.ones(n, 1, dtype=torch.bool)
    next_ = {"observation": obs, "reward": -10 * (action - 0.5 * obs[:, :1]) ** 2}
    next_.update(terminated=flag, truncated=~flag, done=flag)
    return TensorDict(observation=obs, action=action, next=next_, batch_size=[n])


def _max_abs(td: TensorDict) -> float:
    return max(value.abs().max().item() for value in td.values(True, True))


def _deterministic(actor, obs: torch.Tensor) -> torch.Tensor:
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(TensorDict(observation=obs, batch_size=obs.shape[:-1]))["action"]


def test_sac_learns_the_best_action_of_a_contextual_bandit():
    torch.manual_seed(0)
    agent = SACAgent(2, 1, SACConfig(hidden=(32, 32), lr=3e-3, batch_size=128))
    test = _bandit(256)

    def error() -> float:
        best = 0.5 * test["observation"][:, :1]
        return (_deterministic(agent.actor, test["observation"]) - best).abs().mean().item()

    before, target_before = error(), agent.loss.target_qvalue_network_params.clone()
    for _ in range(150):
        out = agent.update(_bandit(128))
    assert before > 0.15 and error() < 0.1
    assert out["alpha"] < 0.9  # the temperature is learned (target entropy -action_dim)
    moved = _max_abs(agent.loss.target_qvalue_network_params - target_before)
    assert 0 < moved < _max_abs(agent.loss.qvalue_network_params - target_before)  # tau < 1


def test_layer_norm_critic_ensemble_and_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    config = SACConfig(hidden=(16, 16), layer_norm=True, num_qvalue_nets=5, batch_size=8)
    agent = SACAgent(2, 1, config)
    # LayerNorm in the critics only (RLPD's): the actor stays a plain MLP
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in agent.actor.modules())
    assert sum(isinstance(m, torch.nn.LayerNorm) for m in agent.loss.qvalue_network.modules()) == 2
    weights = agent.loss.qvalue_network_params["module", "0", "weight"]
    assert weights.shape == (5, 16, 3) and (weights[0] != weights[1]).any()
    agent.update(_bandit(8))
    save_checkpoint(agent.state_dict(), tmp_path / "agent.pt")
    copies = [SACAgent.from_state_dict(load_checkpoint(tmp_path / "agent.pt"))]
    copies.append(SACAgent.from_state_dict(agent.state_dict()))  # in memory: nothing shared
    batch = _bandit(8)
    for other in copies:
        with torch.random.fork_rng():
            other.update(batch)
    agent.update(batch)  # same RNG draws, same Adam moments: the same step
    mine = agent.loss.state_dict()
    for other in copies:
        theirs = other.loss.state_dict()
        assert mine.keys() == theirs.keys()
        assert all(torch.equal(mine[k], theirs[k]) for k in mine)


def _log_steps(run_dir) -> list[int]:
    with open(run_dir / "log.csv", newline="") as f:
        return [int(row["env_steps"]) for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """200 env steps of SAC on hopper: threshold -1e9 is crossed at the first evaluation."""
    path = tmp_path_factory.mktemp("behaviour") / "hopper"
    argv = ["task=hopper", f"run_dir={path}", "total_steps=200", "thresholds=[-1e9,1e9]"]
    assert behaviour.main(argv + TINY) == 0
    return path


def test_behaviour_writes_log_last_and_first_crossing_snapshot(run_dir):
    assert _log_steps(run_dir) == [100, 200]
    snapshot = load_checkpoint(behaviour.threshold_path(run_dir, -1e9))
    assert snapshot["replay_count"] == 100 and snapshot["counters"]["env_steps"] == 100
    assert "optimizers" not in snapshot["agent"]
    assert not behaviour.threshold_path(run_dir, 1e9).exists()
    last = load_checkpoint(run_dir / "last.pt")
    assert last["counters"]["crossed"] == [-1e9] and len(last["replay"]) == 200
    medium_replay = replay_transitions(run_dir / "last.pt", behaviour.threshold_path(run_dir, -1e9))
    assert torch.equal(medium_replay["observation"], last["replay"]["observation"][:100])


def test_resume_continues_without_repeating_a_step(run_dir, tmp_path):
    resumed = tmp_path / "hopper"
    shutil.copytree(run_dir, resumed)
    before = load_checkpoint(resumed / "last.pt")
    argv = ["task=hopper", f"run_dir={resumed}"] + TINY
    assert behaviour.main(argv + ["total_steps=200"]) == 2  # exists, no resume=true
    assert behaviour.main(argv + ["total_steps=300", "resume=true"]) == 0
    after = load_checkpoint(resumed / "last.pt")
    assert _log_steps(resumed) == [100, 200, 300]
    assert after["counters"]["env_steps"] == 300
    assert after["counters"]["updates"] == before["counters"]["updates"] + 100
    replay = after["replay"]
    assert len(replay) == 300
    assert torch.equal(replay["observation"][:200], before["replay"]["observation"])
    assert replay["next", "done"][199].item()  # the interrupted episode ends there
    assert behaviour.main(argv + ["total_steps=300", "resume=true"]) == 0  # nothing left
    assert _log_steps(resumed) == [100, 200, 300]


def test_behaviour_stops_on_sigterm_with_a_checkpoint_and_resumes(run_dir, tmp_path, monkeypatch):
    """SIGTERM between evaluations writes ``last.pt`` at the batch boundary; the resumed run
    takes no step twice and evaluates where an uninterrupted one would."""
    resumed = tmp_path / "hopper"
    shutil.copytree(run_dir, resumed)
    updates_before = load_checkpoint(resumed / "last.pt")["counters"]["updates"]
    update, calls = SACAgent.update, []

    def update_then_signal(self, batch):
        calls.append(1)
        if len(calls) == 25:  # env step 225, between evaluations
            signal.raise_signal(signal.SIGTERM)
        return update(self, batch)

    monkeypatch.setattr(SACAgent, "update", update_then_signal)
    argv = ["task=hopper", f"run_dir={resumed}", "resume=true"] + TINY
    with pytest.raises(RunStopped) as info:
        behaviour.main(argv + ["total_steps=300"])
    assert info.value.code == 128 + signal.SIGTERM
    state = load_checkpoint(resumed / "last.pt")
    assert state["counters"]["env_steps"] == 230 and len(state["replay"]) == 230
    assert _log_steps(resumed) == [100, 200]
    monkeypatch.undo()
    assert behaviour.main(argv + ["total_steps=300"]) == 0
    after = load_checkpoint(resumed / "last.pt")
    assert after["counters"]["env_steps"] == 300
    assert after["counters"]["updates"] == updates_before + 100  # one per env step, none twice
    assert _log_steps(resumed) == [100, 200, 300]


def test_collect_records_the_sac_policy(run_dir, tmp_path):
    snapshot = behaviour.threshold_path(run_dir, -1e9)
    collect("hopper", "test/hopper/sac-v0", 2, policy=f"sac:{snapshot}", root=tmp_path)
    collect(
        "hopper", "test/hopper/noisy-v0", 2, policy=f"sac:{snapshot}", action_noise=0.3,
        root=tmp_path,
    )  # fmt: skip
    env = make_env("hopper")
    actor = load_sac_policy(snapshot)
    for dataset_id in ("test/hopper/sac-v0", "test/hopper/noisy-v0"):
        td = load_minari(dataset_id, root=tmp_path)
        check_dataset_matches_env(td, env)  # 11-dim observations, 3-dim actions
        assert td["episode"].unique().tolist() == [0, 1]
        assert td["action"].abs().max() <= 1.0
        gap = (td["action"] - _deterministic(actor, td["observation"])).abs()
        if dataset_id.endswith("sac-v0"):
            assert gap.max() < 1e-5  # the snapshot's deterministic policy acted
        else:
            assert 0.1 < gap.mean() < 0.3  # N(0, 0.3) noise, clipped: E|noise| ~ 0.24 at most
    env.close()
    argv = ["task=halfcheetah", "dataset_id=test/hc/sac-v0", "episodes=1", f"root={tmp_path}"]
    assert collect_main(argv + [f"policy=sac:{snapshot}"]) == 2  # a hopper policy


def test_replay_up_to_a_snapshot_is_a_minari_dataset(run_dir, tmp_path):
    """D4RL's medium-replay: the transitions the agent collected until its snapshot."""
    last, snapshot = run_dir / "last.pt", behaviour.threshold_path(run_dir, -1e9)
    collect_replay("hopper", "test/hopper/replay-v0", last, upto=snapshot, root=tmp_path)
    td = load_minari("test/hopper/replay-v0", root=tmp_path)
    env = make_env("hopper")
    check_dataset_matches_env(td, env)
    env.close()
    replay = load_checkpoint(last)["replay"][:100]
    assert len(td) == 100 and torch.equal(td["observation"], replay["observation"])
    assert torch.equal(td["next", "observation"], replay["next", "observation"])
    assert torch.equal(td["next", "reward"], replay["next", "reward"])
    assert torch.equal(td["next", "terminated"], replay["next", "terminated"])
    assert td["next", "done"][-1].item()  # the cut at the snapshot ends the last episode
    assert td["episode"].unique().numel() == int(replay["next", "done"][:99].sum()) + 1
    argv = ["task=hopper", "dataset_id=test/hopper/r-v1", f"replay={last}", f"root={tmp_path}"]
    assert collect_main(argv + ["episodes=3"]) == 2  # replay= records no new episodes
