"""Offline loaders: Minari datasets recorded here with DataCollector on real MuJoCo envs, D4RL and
Robomimic hdf5 files written here in their real layouts, and every validation error."""

from __future__ import annotations

import os
import shutil
import warnings

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv

from torchrl_modip.data.errors import DatasetError
from torchrl_modip.data.loaders import (
    ACTION_ATOL,
    MINARI_ROOT_ENV,
    check_dataset_matches_env,
    dataset_fingerprint,
    load_d4rl_hdf5,
    load_minari,
    load_robomimic_hdf5,
    minari_root,
)

HOPPER_ID = "test/hopper/random-v0"
MAZE_ID = "test/pointmaze/random-v0"


def _record(root, dataset_id: str, env: gym.Env, episodes: int) -> None:
    """Record random episodes with Minari's DataCollector into ``root``."""
    with minari_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Minari warns about unset metadata (author, ...)
        collector = minari.DataCollector(env)
        collector.action_space.seed(0)
        for seed in range(episodes):
            collector.reset(seed=seed)
            done = False
            while not done:
                _, _, terminated, truncated, _ = collector.step(collector.action_space.sample())
                done = terminated or truncated
        collector.create_dataset(dataset_id=dataset_id, algorithm_name="random")
        collector.close()


@pytest.fixture(scope="module")
def minari_root_dir(tmp_path_factory):
    """A Minari root with a Hopper dataset (terminated and truncated episodes) and a PointMaze
    dataset (Dict observations, like D4RL kitchen)."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    root = tmp_path_factory.mktemp("minari")
    _record(root, HOPPER_ID, gym.make("Hopper-v5", max_episode_steps=15), episodes=4)
    _record(root, MAZE_ID, gym.make("PointMaze_UMaze-v3", max_episode_steps=12), episodes=2)
    return root


def _minari_episodes(root, dataset_id):
    with minari_root(root):
        return list(minari.load_dataset(dataset_id).iterate_episodes())


def _assert_matches_minari(td, episodes, obs_of=lambda obs: obs):
    """``td`` holds exactly Minari's own reading of ``episodes``, in order, in TED layout."""
    assert td.batch_size == (sum(len(ep) for ep in episodes),)
    start = 0
    for ep in episodes:
        part, obs = td[start : start + len(ep)], obs_of(ep.observations)
        start += len(ep)
        f32 = {"dtype": torch.float32}
        torch.testing.assert_close(part["observation"], torch.tensor(obs[:-1], **f32))
        torch.testing.assert_close(part["next", "observation"], torch.tensor(obs[1:], **f32))
        torch.testing.assert_close(part["action"], torch.tensor(ep.actions, **f32))
        torch.testing.assert_close(part["next", "reward"], torch.tensor(ep.rewards, **f32)[:, None])
        assert part["next", "terminated"].squeeze(-1).tolist() == ep.terminations.tolist()
        assert part["next", "truncated"].squeeze(-1).tolist() == ep.truncations.tolist()
        assert (part["episode"] == ep.id).all()
    done = td["next", "terminated"] | td["next", "truncated"]
    assert torch.equal(td["next", "done"], done)
    assert td["episode"].dtype == torch.int64 and td["next", "done"].dtype == torch.bool


def test_minari_values_equal_minari_reading(minari_root_dir):
    episodes = _minari_episodes(minari_root_dir, HOPPER_ID)
    flags = {(bool(ep.terminations[-1]), bool(ep.truncations[-1])) for ep in episodes}
    assert flags == {(True, False), (False, True)}, "fixture should end episodes both ways"
    td = load_minari(HOPPER_ID, root=minari_root_dir)
    _assert_matches_minari(td, episodes)
    assert td["observation"].shape[-1] == 11 and td["action"].shape[-1] == 3


def test_minari_reads_env_var_root_and_restores_it(minari_root_dir, monkeypatch, tmp_path):
    monkeypatch.setenv(MINARI_ROOT_ENV, str(minari_root_dir))
    assert len(load_minari(HOPPER_ID)) > 0
    monkeypatch.setenv(MINARI_ROOT_ENV, str(tmp_path))
    with pytest.raises(DatasetError):
        load_minari(HOPPER_ID)
    load_minari(HOPPER_ID, root=minari_root_dir)
    assert os.environ[MINARI_ROOT_ENV] == str(tmp_path)


def test_minari_dict_observations_use_observation_entry(minari_root_dir):
    episodes = _minari_episodes(minari_root_dir, MAZE_ID)
    td = load_minari(MAZE_ID, root=minari_root_dir)
    _assert_matches_minari(td, episodes, obs_of=lambda obs: obs["observation"])
    assert td["observation"].shape[-1] == 4


def test_minari_missing_dataset_message(tmp_path):
    with pytest.raises(DatasetError) as info:
        load_minari("mujoco/hopper/expert-v0", root=tmp_path)
    message = str(info.value)
    for part in ("mujoco/hopper/expert-v0", str(tmp_path), "minari download", "collect"):
        assert part in message


def test_minari_download_failure_is_clear(tmp_path, monkeypatch):
    def offline(dataset_id, force_download=False):
        raise ConnectionError("no network")

    monkeypatch.setattr(minari, "download_dataset", offline)
    with pytest.raises(DatasetError, match="download failed.*no network.*minari download"):
        load_minari("mujoco/hopper/expert-v0", root=tmp_path, download=True)


def test_minari_malformed_id():
    with pytest.raises(DatasetError, match="namespace/name-vN"):
        load_minari("not an id")


@pytest.fixture
def hopper_copy(minari_root_dir, tmp_path):
    """A private copy of the Hopper dataset whose hdf5 file the test may damage."""
    shutil.copytree(minari_root_dir, tmp_path / "root")
    return tmp_path / "root", tmp_path / "root" / HOPPER_ID / "data" / "main_data.hdf5"


def test_minari_nan_names_episode_and_field(hopper_copy):
    root, path = hopper_copy
    with h5py.File(path, "a") as file:
        file["episode_1/actions"][2, 0] = np.nan
    with pytest.raises(DatasetError, match=r"field 'episode_1/actions'.*NaN.*row 2"):
        load_minari(HOPPER_ID, root=root)


def test_minari_corrupt_file(hopper_copy):
    root, path = hopper_copy
    path.write_bytes(b"not hdf5")
    with pytest.raises(DatasetError, match="cannot be read"):
        load_minari(HOPPER_ID, root=root)


# ---------------------------------------------------------------------------------------------
# D4RL hdf5


def _d4rl_arrays(with_next: bool = True) -> dict[str, np.ndarray]:
    """12 rows: a terminated episode (rows 0-3), a timed-out one (4-8), an unfinished one."""
    rng = np.random.default_rng(0)
    n = 12
    arrays = {
        "observations": rng.normal(size=(n, 5)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": np.isin(np.arange(n), [3]),
        "timeouts": np.isin(np.arange(n), [8]),
    }
    if with_next:
        arrays["next_observations"] = rng.normal(size=(n, 5)).astype(np.float32)
    return arrays


def _write_hdf5(path, arrays: dict[str, np.ndarray]):
    with h5py.File(path, "w") as file:
        for key, value in arrays.items():
            file.create_dataset(key, data=value)
    return path


def test_d4rl_with_next_observations(tmp_path):
    arrays = _d4rl_arrays()
    td = load_d4rl_hdf5(_write_hdf5(tmp_path / "d.hdf5", arrays))
    assert td.batch_size == (12,)
    assert torch.equal(td["observation"], torch.from_numpy(arrays["observations"]))
    assert torch.equal(td["next", "observation"], torch.from_numpy(arrays["next_observations"]))
    assert torch.equal(td["action"], torch.from_numpy(arrays["actions"]))
    assert torch.equal(td["next", "reward"][:, 0], torch.from_numpy(arrays["rewards"]))
    assert td["episode"].tolist() == [0] * 4 + [1] * 5 + [2] * 3
    assert td["next", "terminated"][:, 0].nonzero().flatten().tolist() == [3]
    assert td["next", "truncated"][:, 0].nonzero().flatten().tolist() == [8, 11]
    assert td["next", "done"][:, 0].nonzero().flatten().tolist() == [3, 8, 11]


def test_fingerprint_names_the_content_not_the_file(tmp_path):
    """Two files with the same arrays share a fingerprint; one changed value, one flag or a
    dtype changes it; the order keys were inserted in does not."""
    arrays = _d4rl_arrays()
    a = load_d4rl_hdf5(_write_hdf5(tmp_path / "a.hdf5", arrays))
    b = load_d4rl_hdf5(_write_hdf5(tmp_path / "b.hdf5", arrays))
    assert dataset_fingerprint(a) == dataset_fingerprint(b)
    assert len(dataset_fingerprint(a)) == 16
    reordered = TensorDict({k: a.get(k) for k in reversed(list(a.keys())) if k != "next"}, [12])
    reordered["next"] = a["next"]
    assert dataset_fingerprint(reordered) == dataset_fingerprint(a)
    for change in (
        lambda td: td["action"][5].add_(1e-6),
        lambda td: td["next", "terminated"][0].logical_not_(),
        lambda td: td.set("episode", td["episode"].int()),
    ):
        other = a.clone()
        change(other)
        assert dataset_fingerprint(other) != dataset_fingerprint(a)


def test_d4rl_without_next_observations_keeps_terminations(tmp_path):
    arrays = _d4rl_arrays(with_next=False)
    td = load_d4rl_hdf5(_write_hdf5(tmp_path / "d.hdf5", arrays))
    # Row 3 terminates: kept, its own observation fills the next one (masked in any target).
    # Rows 8 (time-out) and 11 (end of file) have no successor in the file: dropped.
    kept = [0, 1, 2, 3, 4, 5, 6, 7, 9, 10]
    successor = [1, 2, 3, 3, 5, 6, 7, 8, 10, 11]
    obs = torch.from_numpy(arrays["observations"])
    assert torch.equal(td["observation"], obs[kept])
    assert torch.equal(td["next", "observation"], obs[successor])
    assert torch.equal(td["action"], torch.from_numpy(arrays["actions"])[kept])
    assert torch.equal(td["next", "reward"][:, 0], torch.from_numpy(arrays["rewards"])[kept])
    assert td["episode"].tolist() == [0] * 4 + [1] * 4 + [2] * 2
    assert td["next", "terminated"][:, 0].nonzero().flatten().tolist() == [3]
    assert td["next", "truncated"][:, 0].nonzero().flatten().tolist() == [7, 9]
    assert td["next", "done"][:, 0].nonzero().flatten().tolist() == [3, 7, 9]


def test_d4rl_terminal_last_row_is_kept(tmp_path):
    arrays = {k: v[:4] for k, v in _d4rl_arrays(with_next=False).items()}  # ends terminated
    td = load_d4rl_hdf5(_write_hdf5(tmp_path / "d.hdf5", arrays))
    assert td.batch_size == (4,) and td["next", "terminated"][:, 0].tolist() == [0, 0, 0, 1]
    assert torch.equal(td["next", "observation"][3], td["observation"][3])


# ---------------------------------------------------------------------------------------------
# Robomimic hdf5

_KEYS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def _robomimic_demos() -> dict[str, dict[str, np.ndarray]]:
    """Demos stored out of numeric order, with an extra obs key the loader must ignore."""
    rng = np.random.default_rng(1)
    demos = {}
    for name, length, success in (("demo_10", 3, True), ("demo_2", 4, False), ("demo_0", 2, True)):
        demo = {"actions": rng.uniform(-1, 1, (length, 7)), "rewards": np.zeros(length)}
        demo["dones"] = np.zeros(length, dtype=np.int64)
        demo["dones"][-1] = int(success)
        for part in ("obs", "next_obs"):
            for key, dim in {**_KEYS, "robot0_joint_pos": 7}.items():
                demo[f"{part}/{key}"] = rng.normal(size=(length, dim))
        demos[name] = demo
    return demos


def _write_robomimic(path, demos):
    with h5py.File(path, "w") as file:
        for name, demo in demos.items():
            for key, value in demo.items():
                file.create_dataset(f"data/{name}/{key}", data=value)
        file.create_group("mask")  # real files also hold train/valid masks
    return path


def test_robomimic_layout_order_and_flags(tmp_path):
    demos = _robomimic_demos()
    td = load_robomimic_hdf5(_write_robomimic(tmp_path / "r.hdf5", demos))
    order = ["demo_0", "demo_2", "demo_10"]
    assert td["episode"].tolist() == [0] * 2 + [2] * 4 + [10] * 3
    for part, key in (("obs", "observation"), ("next_obs", ("next", "observation"))):
        expected = np.concatenate(
            [np.concatenate([demos[d][f"{part}/{k}"] for k in _KEYS], axis=-1) for d in order]
        )
        torch.testing.assert_close(td[key], torch.tensor(expected, dtype=torch.float32))
    actions = np.concatenate([demos[d]["actions"] for d in order])
    torch.testing.assert_close(td["action"], torch.tensor(actions, dtype=torch.float32))
    assert td["next", "terminated"][:, 0].tolist() == [0, 1, 0, 0, 0, 0, 0, 0, 1]
    assert td["next", "truncated"][:, 0].tolist() == [0, 0, 0, 0, 0, 1, 0, 0, 0]
    assert td["next", "done"].dtype == torch.bool and td["next", "reward"].shape == (9, 1)


def test_robomimic_custom_obs_keys(tmp_path):
    demos = _robomimic_demos()
    path = _write_robomimic(tmp_path / "r.hdf5", demos)
    td = load_robomimic_hdf5(path, obs_keys=["robot0_eef_pos", "robot0_joint_pos"])
    expected = np.concatenate(
        [demos["demo_0"]["obs/robot0_eef_pos"], demos["demo_0"]["obs/robot0_joint_pos"]], axis=-1
    )
    torch.testing.assert_close(td["observation"][:2], torch.tensor(expected, dtype=torch.float32))


# ---------------------------------------------------------------------------------------------
# Validation: every problem raises a DatasetError naming the file, the field and the problem.


def _d4rl_file(tmp_path, change, key):
    arrays = _d4rl_arrays()
    change(arrays, key)
    return load_d4rl_hdf5, _write_hdf5(tmp_path / "bad.hdf5", arrays), key


def _robomimic_file(tmp_path, change, key):
    demos = _robomimic_demos()
    change(demos["demo_2"], key)
    return load_robomimic_hdf5, _write_robomimic(tmp_path / "bad.hdf5", demos), f"data/demo_2/{key}"


def _setter(value):
    def change(fields, key):
        fields[key] = fields[key].astype(np.float64)
        fields[key][1, 0] = value

    return change


def _drop(fields, key):
    del fields[key]


def _shorten(fields, key):
    fields[key] = fields[key][:-1]


def _empty(fields, key):
    for name in fields:
        fields[name] = fields[name][:0]


CASES = {  # name: (change, field for d4rl, field for robomimic, problem in the message)
    "nan": (_setter(np.nan), "observations", "obs/object", "NaN"),
    "inf": (_setter(np.inf), "next_observations", "next_obs/robot0_eef_pos", "inf"),
    "action": (_setter(1.5), "actions", "actions", r"outside \[-1, 1\]"),
    "missing": (_drop, "actions", "obs/robot0_eef_quat", "missing"),
    "length": (_shorten, "rewards", "rewards", "rows but"),
    "empty": (_empty, "observations", "obs/object", "empty"),
}


@pytest.mark.parametrize("make_file", [_d4rl_file, _robomimic_file], ids=["d4rl", "robomimic"])
@pytest.mark.parametrize("case", list(CASES))
def test_validation_errors(tmp_path, make_file, case):
    change, d4rl_key, robomimic_key, problem = CASES[case]
    key = d4rl_key if make_file is _d4rl_file else robomimic_key
    loader, path, field = make_file(tmp_path, change, key)
    with pytest.raises(DatasetError, match=problem) as info:
        loader(path)
    assert str(path) in str(info.value) and f"field '{field}'" in str(info.value)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("loader", [load_d4rl_hdf5, load_robomimic_hdf5])
def test_corrupt_and_missing_files(tmp_path, loader):
    path = tmp_path / "corrupt.hdf5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    with pytest.raises(DatasetError, match="cannot be read as HDF5") as info:
        loader(path)
    assert str(path) in str(info.value)
    with pytest.raises(DatasetError, match="file not found"):
        loader(tmp_path / "absent.hdf5")


def test_robomimic_without_demos(tmp_path):
    path = tmp_path / "r.hdf5"
    with h5py.File(path, "w") as file:
        file.create_group("data")
    with pytest.raises(DatasetError, match="field 'data'.*no demos"):
        load_robomimic_hdf5(path)


def test_action_tolerance_is_clipped(tmp_path):
    arrays = _d4rl_arrays()
    arrays["actions"][0, 0] = 1.0 + ACTION_ATOL / 2
    arrays["actions"][1, 0] = -1.0 - ACTION_ATOL / 2
    td = load_d4rl_hdf5(_write_hdf5(tmp_path / "d.hdf5", arrays))
    assert td["action"].abs().max() == 1.0


def test_dataset_error_pickles():
    import pickle

    err = pickle.loads(pickle.dumps(DatasetError("f.hdf5", "is bad", field="x", fix="Fix it.")))
    assert str(err) == "f.hdf5, field 'x': is bad. Fix it." and err.field == "x"


def test_check_dataset_matches_env(tmp_path):
    td = load_d4rl_hdf5(_write_hdf5(tmp_path / "d.hdf5", _d4rl_arrays()))  # obs 5, action 2
    env = GymEnv("Hopper-v5")  # obs 11, action 3
    with pytest.raises(DatasetError, match=r"observation shape \(5,\).*expects \(11,\)"):
        check_dataset_matches_env(td, env, name="d.hdf5")
    hopper_like = TensorDict(
        observation=torch.zeros(4, 11), action=torch.zeros(4, 2), batch_size=[4]
    )
    with pytest.raises(DatasetError, match=r"field 'action'.*\(2,\).*\(3,\)"):
        check_dataset_matches_env(hopper_like, env)
    hopper_like["action"] = torch.zeros(4, 3)
    check_dataset_matches_env(hopper_like, env)
    env.close()
