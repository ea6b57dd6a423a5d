"""``python -m torchrl_modip.collect``: real Minari datasets from the project's envs, read back by
``load_minari`` with the shapes ``make_env`` has."""

from __future__ import annotations

import subprocess
import sys

import minari
import numpy as np
import pytest
import torch

from torchrl_modip.collect import collect, main
from torchrl_modip.data.errors import DatasetError
from torchrl_modip.data.loaders import (
    check_dataset_matches_env,
    dataset_fingerprint,
    load_minari,
    minari_root,
)
from torchrl_modip.envs import make_env
from torchrl_modip.training import TrainConfig, recording, save_checkpoint


def test_collect_command_end_to_end(tmp_path):
    dataset_id = "test/hopper/random-v0"
    command = [sys.executable, "-m", "torchrl_modip.collect", "task=hopper",
               f"dataset_id={dataset_id}", "episodes=2", f"root={tmp_path}"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert str(tmp_path / dataset_id) in result.stdout

    td = load_minari(dataset_id, root=tmp_path)
    # The summary line: read back, with the episode returns and the data's fingerprint.
    returns = [float(td["next", "reward"][td["episode"].flatten() == i].sum()) for i in (0, 1)]
    assert f"return {sum(returns) / 2:.1f} mean" in result.stdout
    assert f"fingerprint {dataset_fingerprint(td)}" in result.stdout
    env = make_env("hopper")
    check_dataset_matches_env(td, env)
    env.close()
    assert td["episode"].unique().tolist() == [0, 1]
    assert td["action"].abs().max() <= 1.0
    with minari_root(tmp_path):
        episodes = list(minari.load_dataset(dataset_id).iterate_episodes())
    assert [ep.id for ep in episodes] == [0, 1] and len(td) == sum(len(ep) for ep in episodes)
    obs = np.concatenate([ep.observations[:-1] for ep in episodes])
    torch.testing.assert_close(td["observation"], torch.tensor(obs, dtype=torch.float32))
    assert td["next", "done"][:, 0].nonzero().flatten().tolist() == [
        len(episodes[0]) - 1,
        len(td) - 1,
    ]


def test_seeded_reproducible_and_overwrite(tmp_path):
    first = collect("hopper", "test/hopper/a-v0", 2, seed=3, root=tmp_path)
    collect("hopper", "test/hopper/b-v0", 2, seed=3, root=tmp_path)
    a, b = (load_minari(f"test/hopper/{n}-v0", root=tmp_path) for n in "ab")
    assert (a == b).all()
    assert dataset_fingerprint(a) == dataset_fingerprint(b)
    with pytest.raises(DatasetError, match="already exists.*overwrite=true"):
        collect("hopper", "test/hopper/a-v0", 1, root=tmp_path)
    assert collect("hopper", "test/hopper/a-v0", 1, seed=4, root=tmp_path, overwrite=True) == first
    c = load_minari("test/hopper/a-v0", root=tmp_path)
    assert c["episode"].unique().tolist() == [0]
    assert dataset_fingerprint(c) != dataset_fingerprint(a)


def test_kitchen_keeps_minari_dict_layout_and_env_observation(tmp_path):
    collect("kitchen-complete", "test/kitchen/random-v0", 1, root=tmp_path)
    with minari_root(tmp_path):
        dataset = minari.load_dataset("test/kitchen/random-v0")
    assert set(dataset.observation_space.spaces) == {"observation", "achieved_goal", "desired_goal"}
    td = load_minari("test/kitchen/random-v0", root=tmp_path)
    env = make_env("kitchen-complete")
    check_dataset_matches_env(td, env)  # 59-dim vector, 9 actions
    env.close()
    assert len(td) == 280 and td["next", "truncated"][-1].item()
    assert torch.equal(td["observation"][1:], td["next", "observation"][:-1])
    assert (td["observation"].std(0) > 0).any()  # steps are distinct arrays, not one alias


@pytest.mark.slow
@pytest.mark.robosuite
def test_robosuite_lift(tmp_path):
    collect("lift", "test/lift/random-v0", 1, root=tmp_path)
    td = load_minari("test/lift/random-v0", root=tmp_path)
    env = make_env("lift")
    check_dataset_matches_env(td, env)  # Robomimic low_dim layout: 19-dim, 7 actions
    env.close()
    assert td["next", "done"][-1].item()


def test_checkpoint_policy_carries_state_within_episodes(tmp_path, monkeypatch):
    """A TorchRL policy acts on the flat observation; keys it writes (like the planner's
    warm-start plan) reach the next step and are cleared at each episode start."""

    def actor(td):
        count = td.get("count", None)
        count = torch.zeros(1) if count is None else count + 1
        return td.update({"action": (0.05 * count).clamp(max=1.0).expand(3), "count": count})

    loaded, hopper_checkpoint = [], {"config": {"task": {"name": "hopper"}}}

    def load_policy(path, device):
        loaded.append((path, device))
        return actor

    # Stand-ins for the training layer's loaders: this tests collect's side of their contract.
    monkeypatch.setattr(recording, "load_policy", load_policy)
    monkeypatch.setattr(recording, "load_checkpoint", lambda path: hopper_checkpoint)
    checkpoint = tmp_path / "agent.pt"
    checkpoint.write_bytes(b"")
    collect("hopper", "test/hopper/agent-v0", 2, policy=str(checkpoint), root=tmp_path)
    assert loaded == [(str(checkpoint), "cpu")]
    td = load_minari("test/hopper/agent-v0", root=tmp_path)
    for episode in td["episode"].unique():
        actions = td["action"][td["episode"] == episode]
        expected = (0.05 * torch.arange(len(actions))).clamp(max=1.0)
        torch.testing.assert_close(actions[:, 0], expected)


@pytest.mark.parametrize(
    "args, message",
    [
        (["task=hopper", "dataset_id=test/x-v0", "episodes=1", "bogus=1"], "unknown argument"),
        (["task=hopper", "dataset_id=test/x-v0"], "missing required argument(s): episodes"),
        (["task=hopper", "dataset_id=test/x-v0", "episodes=two"], "bad value for episodes"),
        (["task=nope", "dataset_id=test/x-v0", "episodes=1"], "Unknown task 'nope'"),
        (["task=hopper", "dataset_id=hopper", "episodes=1"], "not a Minari dataset id"),
        (["task=hopper", "dataset_id=x-v0", "episodes=1"], "has no namespace"),
        (["task=hopper", "dataset_id=test/x-v0", "episodes=1", "policy=none.pt"], "neither"),
    ],
)
def test_cli_errors_are_one_line_exit_2(args, message, capsys, tmp_path):
    assert main([*args, f"root={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("collect: error:") and message in err and err.count("\n") == 1


def test_checkpoint_of_another_task_is_refused_by_name(tmp_path, capsys):
    """Walker2d and HalfCheetah have the same shapes (17/6): only the task name tells them apart."""
    cfg = TrainConfig.from_dict({"task": {"name": "walker2d", "dataset": "x/y-v0"}})
    checkpoint = tmp_path / "walker2d.pt"
    save_checkpoint({"config": cfg.to_dict()}, checkpoint)
    args = ["task=halfcheetah", "dataset_id=test/x-v0", "episodes=1", f"policy={checkpoint}"]
    assert main([*args, f"root={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "checkpoint of task walker2d, not of task halfcheetah" in err


def test_cli_help(capsys):
    assert main(["--help"]) == 0
    assert "policy=random|<checkpoint>" in capsys.readouterr().out
