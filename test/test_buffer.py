"""Tests of action chunks and of the offline/online replay mixing buffer (paper App. C)."""

from __future__ import annotations

import sys

import pytest
import torch
from tensordict import TensorDict

from torchrl_modip.data.buffer import OfflineOnlineBuffer
from torchrl_modip.data.chunks import add_action_chunks

OBS_DIM, ACTION_DIM = 4, 2
STEP, TIME, ENV, ORIGIN = 0, 1, 2, 3  # what observation[..., i] encodes in the synthetic data


def episodes(lengths, *, first_id=0, origin=0.0, seed=0) -> TensorDict:
    """Flat TED data; observation[..., STEP] is the step within the episode."""
    gen = torch.Generator().manual_seed(seed)
    lengths = torch.as_tensor(lengths)
    n = int(lengths.sum())
    episode = torch.repeat_interleave(torch.arange(len(lengths)), lengths) + first_id
    starts = torch.repeat_interleave(lengths.cumsum(0) - lengths, lengths)
    obs = torch.randn(n, OBS_DIM, generator=gen)
    obs[:, STEP] = (torch.arange(n) - starts).float()
    obs[:, ORIGIN] = origin
    last = torch.zeros(n, 1, dtype=torch.bool)
    last[lengths.cumsum(0) - 1] = True
    return TensorDict(
        {
            "observation": obs,
            "action": torch.rand(n, ACTION_DIM, generator=gen) * 2 - 1,
            "episode": episode,
            "next": {
                "observation": obs + 1,
                "reward": torch.randn(n, 1, generator=gen),
                "terminated": last.clone(),
                "truncated": torch.zeros_like(last),
                "done": last.clone(),
            },
        },
        batch_size=[n],
    )


def env_streams(n_envs: int, length: int, *, seed: int) -> TensorDict:
    """[n_envs, length] collector-like streams of random-length episodes with traj ids only.

    observation[..., TIME] is the env's time index and observation[..., ENV] the env index; the
    episode id lives in ("collector", "traj_ids"), unique over all envs, as collectors write it.
    """
    gen = torch.Generator().manual_seed(seed)
    streams = []
    next_id = 0
    for env in range(n_envs):
        lengths = torch.randint(1, 40, (length,), generator=gen)
        lengths = lengths[: int((lengths.cumsum(0) < length).sum()) + 1]
        lengths[-1] -= int(lengths.sum()) - length
        stream = episodes(lengths, first_id=next_id, seed=seed + env)
        next_id += len(lengths)
        stream["observation"][:, TIME] = torch.arange(length).float()
        stream["observation"][:, ENV] = float(env)
        stream["collector", "traj_ids"] = stream.pop("episode")
        streams.append(stream)
    return torch.stack(streams)


def chunk_reference(td: TensorDict, chunk_len: int) -> torch.Tensor:
    """Python-loop definition of the chunks, for a flat TED TensorDict."""
    episode, action = td["episode"].tolist(), td["action"]
    out = []
    for i in range(len(episode)):
        last = i
        while last + 1 < len(episode) and episode[last + 1] == episode[i]:
            last += 1
        out.append(torch.stack([action[min(i + k, last)] for k in range(chunk_len)]))
    return torch.stack(out)


def assert_within_episodes(batch: TensorDict) -> None:
    """Every sequence lies in one episode, on consecutive steps."""
    episode, step = batch["episode"], batch["observation"][..., STEP]
    assert (episode == episode[:, :1]).all()
    assert (step.diff(dim=1) == 1).all()


def make_buffer(offline=None, **kwargs) -> OfflineOnlineBuffer:
    offline = episodes([30, 3, 50, 17, 1, 40]) if offline is None else offline
    kwargs = {"online_capacity": 400, "slice_len": 4, "batch_size": 32, **kwargs}
    return OfflineOnlineBuffer(offline, **kwargs)


def test_add_action_chunks_values_and_padding():
    td = episodes([5, 1, 3, 7], first_id=10)
    out = add_action_chunks(td, 4)
    assert "action_chunk" not in td.keys()
    assert out["action_chunk"].shape == (16, 4, ACTION_DIM)
    torch.testing.assert_close(out["action_chunk"], chunk_reference(td, 4), rtol=0, atol=0)
    # Episode [5, 6) has one step: its chunk repeats its only action.
    assert (out["action_chunk"][5] == td["action"][5]).all()
    # Last step of the first episode: padded with its own action, not the next episode's.
    assert (out["action_chunk"][4] == td["action"][4]).all()
    assert (out["action_chunk"][2] == td["action"][[2, 3, 4, 4]]).all()
    assert (add_action_chunks(td, 1)["action_chunk"][:, 0] == td["action"]).all()
    assert out["observation"].data_ptr() == td["observation"].data_ptr()  # no copy


def test_beta_schedule():
    buffer = make_buffer(beta_steps=1000)
    assert buffer.beta(0) == pytest.approx(0.05)
    assert buffer.beta(500) == pytest.approx(0.275)
    assert buffer.beta(1000) == pytest.approx(0.5)
    assert buffer.beta(2000) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "batch_size, expected", [(256, [13, 70, 128, 128]), (7, [0, 2, 4, 4]), (1, [0, 0, 0, 0])]
)
def test_exact_mixing_fractions(batch_size, expected):
    buffer = make_buffer(batch_size=batch_size, beta_steps=1000, chunk_len=3)
    buffer.extend(episodes([25, 30], first_id=100, origin=1.0))
    for step, n_online in zip([0, 500, 1000, 2000], expected):
        assert buffer.num_online(step) == n_online == round(buffer.beta(step) * batch_size)
        batch = buffer.sample(step)
        assert batch.batch_size == (batch_size, 4)
        is_online = batch["is_online"]
        assert is_online.shape == (batch_size, 4, 1)
        assert int(is_online[:, 0].sum()) == n_online
        # Offline rows first, then online; the flag matches where the data came from.
        n_offline = batch_size - n_online
        assert not is_online[:n_offline].any() and is_online[n_offline:].all()
        assert (batch["observation"][..., ORIGIN] == is_online[..., 0].float()).all()
        assert_within_episodes(batch)


def test_offline_only_until_online_holds_a_full_slice():
    buffer = make_buffer(beta0=0.5, chunk_len=3)  # 2 steps held back per env
    buffer.extend(episodes([2, 3, 1], first_id=100, origin=1.0))  # episodes shorter than 4
    assert buffer.num_online(0) == 0
    running = episodes([6], first_id=200, origin=1.0)
    buffer.extend(running[:5])  # 2 + 3 + 1 + 5 - 2 held back: the 6-step episode has 3 stored
    assert buffer.num_online(0) == 0 and not buffer.sample(0)["is_online"].any()
    assert len(buffer) == len(buffer.offline_buffer) + 9
    buffer.extend(running[5:])  # completes 4 stored steps of episode 200
    assert buffer.num_online(0) == 16
    online = buffer.sample(0)[16:]
    assert (online["episode"] == 200).all()
    assert (online["observation"][..., STEP] == torch.arange(4.0)).all()


def test_offline_slices_never_cross_episodes():
    lengths = torch.randint(1, 12, (200,), generator=torch.Generator().manual_seed(1))
    buffer = make_buffer(episodes(lengths), batch_size=256, slice_len=5, chunk_len=4, seed=0)
    for _ in range(20):
        batch = buffer.sample(0)
        assert batch.batch_size == (256, 5)
        assert_within_episodes(batch)
        assert (batch["action_chunk"][:, :-1, 1] == batch["action"][:, 1:]).all()
    # One episode filling the whole storage: no slice may wrap from its end to its start.
    single = make_buffer(episodes([9]), batch_size=64, seed=0)
    assert_within_episodes(single.sample(0))


@pytest.mark.parametrize("sampler", ["episode", "transition"])
def test_online_interleaved_envs_wrap_around_and_exact_chunks(sampler):
    n_envs, length, chunk_len = 3, 240, 4
    streams = env_streams(n_envs, length, seed=0)
    reference = []
    for stream in streams.unbind(0):
        flat = stream.clone()
        flat["episode"] = flat["collector", "traj_ids"]
        reference.append(add_action_chunks(flat, chunk_len)["action_chunk"])
    reference = torch.stack(reference)  # [n_envs, length, chunk_len, A]
    # 20 steps per env: the storage wraps around many times, episodes last up to 39 steps.
    buffer = make_buffer(
        online_capacity=62, beta0=1.0, beta_final=1.0, chunk_len=chunk_len, sampler=sampler
    )
    offline_len = len(buffer.offline_buffer)
    rng = torch.Generator().manual_seed(0)
    cut = 0
    while cut < length:
        size = int(torch.randint(1, 13, (1,), generator=rng))
        buffer.extend(streams[:, cut : cut + size])
        cut += size
        written = max(min(cut, length) - (chunk_len - 1), 0)
        assert len(buffer) == offline_len + n_envs * min(written, 20)
        if buffer.num_online(0):
            batch = buffer.sample(0)
            assert batch["is_online"].all()
            assert_within_episodes(batch)
            env, time = batch["observation"][..., ENV].long(), batch["observation"][..., TIME]
            assert (env == env[:, :1]).all() and (time.diff(dim=1) == 1).all()
            assert (batch["action_chunk"] == reference[env, time.long()]).all()
    # Everything stored: each env's latest 20 complete steps, with exact chunks.
    stored = buffer.online_buffer.storage[:]
    env, time = stored["observation"][..., ENV].long(), stored["observation"][..., TIME].long()
    assert (env == torch.arange(n_envs)).all()
    assert sorted(time[:, 0].tolist()) == list(range(written - 20, written))
    assert (stored["action_chunk"] == reference[env, time]).all()
    assert (stored["episode"] == streams["collector", "traj_ids"][env, time]).all()


def _collect(env, frames_per_batch: int, total_frames: int) -> list[TensorDict]:
    from torchrl.collectors import Collector

    collector = Collector(
        env, policy=None, frames_per_batch=frames_per_batch, total_frames=total_frames
    )
    batches = [batch.clone() for batch in collector]
    collector.shutdown()  # also closes the env
    return batches


@pytest.mark.parametrize("n_envs", [1, 2])
def test_extend_from_collector_on_mujoco(n_envs):
    from torchrl.envs import GymEnv, SerialEnv

    if n_envs == 1:
        env = GymEnv("Hopper-v5")
    else:
        env = SerialEnv(n_envs, lambda: GymEnv("Hopper-v5"))
    env.set_seed(0)
    batches = _collect(env, frames_per_batch=60 * n_envs, total_frames=240 * n_envs)
    chunk_len = 3
    offline = episodes([40, 60])
    offline["observation"] = torch.randn(100, 11)
    offline["next", "observation"] = torch.randn(100, 11)
    offline["action"] = torch.rand(100, 3) * 2 - 1
    buffer = make_buffer(offline, online_capacity=1000, batch_size=64, chunk_len=chunk_len, seed=0)
    for batch in batches:
        buffer.extend(batch)
    batch = buffer.sample(buffer.beta_steps)
    assert batch.batch_size == (64, 4) and int(batch["is_online"][:, 0].sum()) == 32
    online = batch[32:]
    assert online["observation"].dtype == torch.float32
    assert (online["episode"] == online["episode"][:, :1]).all()
    # Real dynamics: consecutive steps chain next observation to observation.
    assert (online["next", "observation"][:, :-1] == online["observation"][:, 1:]).all()
    assert (online["action_chunk"][:, :-1, 1] == online["action"][:, 1:]).all()
    # Stored chunks equal those of the whole stream although it arrived in 4 pieces.
    whole = torch.cat([b if b.batch_dims == 2 else b.unsqueeze(0) for b in batches], 1)
    stored = buffer.online_buffer.storage[:]  # [steps per env, n_envs]
    assert stored.shape == (240 - (chunk_len - 1), n_envs)
    for env_index in range(n_envs):
        flat = whole[env_index].select("action")
        flat["episode"] = whole[env_index]["collector", "traj_ids"]
        expected = add_action_chunks(flat, chunk_len)["action_chunk"][: stored.shape[0]]
        assert (stored["action_chunk"][:, env_index] == expected).all()
        assert (stored["episode"][:, env_index] == flat["episode"][: stored.shape[0]]).all()


def test_sampling_is_reproducible_under_a_seed():
    def draw(seed):
        buffer = make_buffer(chunk_len=2, beta_steps=10, seed=seed)
        buffer.extend(env_streams(2, 50, seed=3))
        return [buffer.sample(step) for step in (0, 5, 10)]

    first, again, other = draw(7), draw(7), draw(8)
    for a, b in zip(first, again):
        assert (a == b).all()
    assert not all(bool((a == b).all()) for a, b in zip(first, other))


@pytest.mark.parametrize("sampler", ["episode", "transition"])
def test_state_dict_round_trip_continues_identically(sampler):
    """A buffer restored from state_dict holds the same online data and held-back steps and
    draws the same minibatches as the original (what resuming a training run relies on)."""
    original = make_buffer(chunk_len=3, beta_steps=10, seed=5, sampler=sampler)
    original.extend(env_streams(2, 60, seed=1))
    state = original.state_dict()
    restored = make_buffer(chunk_len=3, beta_steps=10, seed=99, sampler=sampler)
    restored.load_state_dict(state)
    assert len(restored) == len(original)
    more = env_streams(2, 20, seed=2)
    continued = more.clone()  # the first collector's ids go on; a new one's restart at 0
    continued["collector", "traj_ids"] += state["next_episode"]
    original.extend(continued)
    restored.extend(more)
    assert len(restored) == len(original)
    for step in (0, 5, 10):
        assert (original.sample(step) == restored.sample(step)).all()


def test_collector_after_restore_starts_new_episode_ids():
    """A collector built after a resume numbers its trajectories from 0 again. Stored next to
    the restored data's last episode (also id 0), the new episode must get a new id, or slices
    would run across the two episodes."""
    stream = episodes([30], first_id=0).unsqueeze(0)
    stream["collector", "traj_ids"] = stream.pop("episode")
    first = make_buffer(beta0=1.0, beta_final=1.0, seed=0)
    first.extend(stream)
    restored = make_buffer(beta0=1.0, beta_final=1.0, seed=0)
    restored.load_state_dict(first.state_dict())
    restored.extend(stream.clone())
    stored = restored.online_buffer[:]["episode"].flatten()
    assert stored.unique().tolist() == [0, 1]
    for step in range(5):
        assert_within_episodes(restored.sample(step))


@pytest.mark.parametrize("sampler", ["episode", "transition"])
def test_sampler_slice_start_frequencies(sampler):
    """One long and four short episodes in each part. "transition": the long episode starts
    slices in proportion to its valid starts (197 of 225, 0.876); "episode": as often as each
    short one (0.2). 5000 slices per part: the tolerance is over 6 standard deviations, and the
    two samplers differ by 0.68 on the long episode."""
    lengths = [200, 10, 10, 10, 10]
    valid = torch.tensor(lengths) - 3  # slice_len 4
    expected = valid / valid.sum() if sampler == "transition" else torch.full((5,), 0.2)
    offline = episodes(lengths)
    buffer = make_buffer(
        offline, batch_size=500, beta0=0.5, beta_final=0.5, sampler=sampler, seed=0
    )
    buffer.extend(episodes(lengths, first_id=100, origin=1.0))
    batches = [buffer.sample(0) for _ in range(20)]
    for batch in batches:
        assert batch.batch_size == (500, 4) and int(batch["is_online"][:, 0].sum()) == 250
        assert_within_episodes(batch)
    first = torch.cat(batches)[:, 0]
    for is_online in (False, True):
        episode = first["episode"][first["is_online"][:, 0] == is_online] - 100 * is_online
        frequency = torch.bincount(episode, minlength=5) / len(episode)
        torch.testing.assert_close(frequency, expected, atol=0.03, rtol=0)


def test_memmap_storage(tmp_path):
    buffer = make_buffer(storage="memmap", scratch_dir=str(tmp_path), chunk_len=2, beta0=0.5)
    buffer.extend(env_streams(2, 30, seed=1))
    batch = buffer.sample(0)
    assert batch.batch_size == (32, 4) and int(batch["is_online"][:, 0].sum()) == 16
    assert_within_episodes(batch)
    assert any((tmp_path / "offline").iterdir()) and any((tmp_path / "online").iterdir())


@pytest.mark.parametrize("storage", ["lazy", "memmap"])
def test_offline_entry_is_stored_and_required_online(storage, tmp_path):
    """``add_offline_entry`` gives every offline step ``fn`` of itself, draws the same
    sequences as before, and from then on an online batch without the entry is refused."""
    plain, with_entry = (
        make_buffer(chunk_len=2, beta0=0.5, seed=3, storage=storage, scratch_dir=str(tmp_path / n))
        for n in ("plain", "with_entry")
    )
    with_entry.add_offline_entry("twice", lambda steps: 2 * steps["observation"], chunk_size=7)
    assert "twice" in with_entry.step_keys and "twice" not in plain.step_keys
    stored = with_entry.offline_buffer[:]
    assert torch.equal(stored["twice"], 2 * stored["observation"])
    for step in (0, 1):
        a, b = plain.sample(step), with_entry.sample(step)
        assert (a == b.exclude("twice")).all()
        assert torch.equal(b["twice"], 2 * b["observation"])
    streams = env_streams(2, 30, seed=1)
    with pytest.raises(KeyError, match="twice"):
        with_entry.extend(streams)
    streams["twice"] = 2 * streams["observation"]
    with_entry.extend(streams)
    batch = with_entry.sample(0)
    assert int(batch["is_online"][:, 0].sum()) == 16
    assert torch.equal(batch["twice"], 2 * batch["observation"])
    with pytest.raises(ValueError, match="already hold"):
        with_entry.add_offline_entry("twice", lambda steps: steps["observation"])
    # an online part written without the entry cannot be given it afterwards
    plain.extend(env_streams(2, 30, seed=1))
    with pytest.raises(ValueError, match="written without 'twice'"):
        plain.add_offline_entry("twice", lambda steps: 2 * steps["observation"])


def test_slice_sampler_needs_no_torchrl_extension(monkeypatch):
    # Importing a module mapped to None raises ImportError: any use of the C++ extension fails.
    monkeypatch.setitem(sys.modules, "torchrl._torchrl", None)
    buffer = make_buffer(chunk_len=2, beta0=0.5)
    buffer.extend(env_streams(1, 30, seed=2))
    assert_within_episodes(buffer.sample(0))


def test_errors():
    with pytest.raises(KeyError, match="episode"):
        make_buffer(episodes([10]).exclude("episode"))
    with pytest.raises(ValueError, match="no episode of at least"):
        make_buffer(episodes([2, 3]))
    with pytest.raises(ValueError, match="'episode' or 'transition'.*'uniform'"):
        make_buffer(sampler="uniform")
    buffer = make_buffer(chunk_len=2)
    buffer.extend(env_streams(2, 10, seed=0))
    with pytest.raises(ValueError, match="envs"):
        buffer.extend(env_streams(3, 10, seed=0))
    with pytest.raises(KeyError, match="traj_ids"):
        buffer.extend(env_streams(2, 10, seed=0).exclude(("collector", "traj_ids")))
