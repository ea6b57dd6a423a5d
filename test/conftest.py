"""Shared test layers: the small datasets every training test reads (recorded once per test
run with the real envs and Minari), the tiny config overrides that make a run take seconds,
and the markers' behaviour (``gpu`` tests are skipped without CUDA).

Markers (registered in ``pyproject.toml``): ``slow`` (minutes; left out of the README's test
command), ``integration`` (a CLI or trainer run end to end, often in a subprocess),
``robosuite`` (builds robosuite envs), ``ray`` (starts a local Ray), ``packaging`` (builds and
installs a wheel), ``gpu`` (needs CUDA).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchrl_modip.training.recording import collect

HOPPER_DATASET = "test/hopper/random-v0"
WALKER_DATASET = "test/walker2d/random-v0"

# Shrinks the smoke preset's sizes so each run takes seconds on one thread (every test module
# that trains starts from these).
TINY_SIZES = [
    "offline.model_steps=10",
    "offline.bc_steps=10",
    "eval.episodes=1",
    "task.max_episode_steps=20",
    "optim.batch_size=8",
    "planner.num_samples=16",
    "planner.num_elites=4",
    "planner.num_prior_samples=4",
    "planner.iterations=1",
    "progress=false",
]
# TINY_SIZES with a 40-step online stage that logs, evaluates and checkpoints inside it.
TINY = [
    *TINY_SIZES,
    "online.total_steps=40",
    "online.frames_per_batch=20",
    "eval.every=40",
    "offline.checkpoint_every=20",
    "offline.log_every=20",
    "online.checkpoint_every=20",
    "online.log_every=20",
]


@pytest.fixture(scope="session")
def minari_root(tmp_path_factory) -> Path:
    """A Minari root holding ``test/hopper/random-v0`` (6 random-policy episodes, seed 0) and
    ``test/walker2d/random-v0`` (2 episodes): real Minari datasets recorded by ``collect``.
    Shared by every test of the run, so tests read it and never write into it."""
    root = tmp_path_factory.mktemp("minari")
    collect("hopper", HOPPER_DATASET, 6, root=root, seed=0)
    collect("walker2d", WALKER_DATASET, 2, root=root, seed=0)
    return root


@pytest.fixture(scope="session")
def tiny_sizes() -> list[str]:
    """Overrides that shrink the smoke preset's networks, budgets and evaluation."""
    return list(TINY_SIZES)


@pytest.fixture(scope="session")
def tiny() -> list[str]:
    """``tiny_sizes`` plus a 40-step online stage with its logs, evaluation and checkpoints."""
    return list(TINY)


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA (marker gpu)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
