"""online.collector=ray: TorchRL's RayCollector on a local Ray started by the
run, one actor per env, weights sent to every actor after each update round, and a tiny
trainer run that stops (SIGTERM) and resumes to the same final env step. Slow: each test starts
and stops a local Ray (20-40 s on a busy 2-core machine)."""

from __future__ import annotations

import functools

import pytest
import torch
from test_faults import csv_steps, resume, stopped_run
from test_training import TINY, compose_cfg

from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.trainer import _make_collect_env

ray = pytest.importorskip("ray")
pytestmark = [pytest.mark.slow, pytest.mark.ray, pytest.mark.integration]


def first_param(module: torch.nn.Module) -> torch.Tensor:
    return next(module.parameters()).detach()


def test_ray_collector_two_actors_get_every_weight_update():
    """Two Ray actors: each batch stacks both actors' steps (different episodes, one row each);
    after every sync both actors plan with the new weights: the version buffer and a changed
    parameter arrive in both before the next batch."""
    cfg = compose_cfg("preset=smoke", *TINY)
    agent = MODIPAgent(cfg, obs_dim=11, action_dim=3)
    planner = agent.planner(cfg.planner)
    primer = planner.make_primer()
    env_fns = [functools.partial(_make_collect_env, cfg.task, seed, primer) for seed in (0, 1)]
    collector = OnlineCollector(
        "ray",
        env_fns,
        planner,
        frames_per_batch=20,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    assert ray.is_initialized()  # the collector started a local Ray
    versions, batches, remote = [], [], []
    try:
        collector.sync(0)
        for i, batch in enumerate(collector):
            batches.append(batch)
            versions.append(batch["policy_version"].tolist())
            with torch.no_grad():  # an update round changes the weights ...
                next(planner.parameters()).add_(1.0)
            collector.sync(i + 1)  # ... and sends them, as the trainer does
            if i == 3:
                remote = collector.collector.get_distant_attr("policy")
                break
    finally:
        collector.shutdown()
    assert not ray.is_initialized()  # and shut it down with itself
    assert all(b.batch_size == (2, 10) for b in batches)
    obs = torch.stack([b["observation"] for b in batches], 1)  # [actor, batch, step, obs]
    assert not torch.equal(obs[0], obs[1])  # two actors, two envs (seeds 0 and 1)
    assert versions == [[[i] * 10] * 2 for i in range(4)], versions
    assert len(remote) == 2
    for copy in remote:
        assert torch.equal(first_param(copy), first_param(planner))
    assert OnlineCollector.staleness(batches[-1], 3) == 0.0


def test_ray_run_stops_and_resumes(minari_root, tmp_path, monkeypatch):  # noqa: F811
    """A tiny run with online.collector=ray (2 actors) stopped by SIGTERM at its first online
    checkpoint resumes to the same final env step, no logged step twice."""
    overrides = ("online.collector=ray", "online.num_envs=2")
    trainer = stopped_run(minari_root, tmp_path, monkeypatch, *overrides)
    assert trainer.state.env_steps == 20 and not ray.is_initialized()
    results = resume(trainer)
    assert results["env_steps"] == 40 and not ray.is_initialized()
    assert csv_steps(trainer.run_dir, "train/loss_q") == [20, 40]
    assert trainer.buffer.online_buffer is not None
