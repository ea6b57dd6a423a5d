"""Recording a Minari dataset with one of the project's behaviour policies, named as
``python -m torchrl_modip.collect`` and ``task.collect_policy`` name them, and reading the
files of a ``python -m torchrl_modip.behaviour`` run (its SAC policy, its replay buffer).

The recording itself (staging, room checks, Minari's writers) is
:mod:`torchrl_modip.data.recording`'s; this module turns a policy name into the policy it
records with (:func:`make_behaviour_policy`):

- ``random``: actions uniform in [-1, 1] from a numpy generator seeded with ``seed``.
- ``<checkpoint path>``: a trained MODIP agent, :func:`~torchrl_modip.training.load_policy`
  (MODIP's planner), called under ``torch.no_grad()`` on a TensorDict holding the flat
  ``"observation"`` that ``make_env`` would give; keys it writes besides ``"action"`` (the
  planner's warm-start plan) are carried to the next step of the episode. The checkpoint must
  have been trained on the recorded task.
- ``sac:<checkpoint path>``: a SAC behaviour policy (``last.pt`` or a ``return_<t>.pt``
  snapshot), acting deterministically (``tanh(loc)``, the policy its evaluation scored),
  through the same path as a MODIP checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

from torchrl_modip.baselines.sac import SACAgent
from torchrl_modip.data.loaders import flat_observation
from torchrl_modip.data.recording import (
    Policy,
    random_policy,
    record_episodes,
    record_transitions,
)
from torchrl_modip.training.agent import load_policy
from torchrl_modip.training.checkpoint import load_checkpoint


def load_sac_policy(path: str | Path, obs_dim: int | None = None) -> ProbabilisticActor:
    """The acting SAC actor of a ``last.pt`` or ``return_<t>.pt`` (eval mode, CPU); ValueError
    when the file is not one, or its policy does not take ``obs_dim``-dim observations."""
    state = load_checkpoint(path)
    if "agent" not in state or "loss" not in state["agent"]:
        raise ValueError(f"{path} is not a checkpoint of python -m torchrl_modip.behaviour")
    if obs_dim is not None and state["agent"]["obs_dim"] != obs_dim:
        raise ValueError(
            f"{path} is a {state['task']} policy on {state['agent']['obs_dim']}-dim "
            f"observations, not {obs_dim}-dim ones"
        )
    return SACAgent.from_state_dict(state["agent"]).actor.eval()


def replay_transitions(last: str | Path, snapshot: str | Path | None = None) -> TensorDictBase:
    """The replay buffer of ``last`` (a ``last.pt``), in collection order, cut to the transitions
    collected until ``snapshot`` (a ``return_<t>.pt`` of the same run) when given."""
    replay = load_checkpoint(last)["replay"]
    if snapshot is None:
        return replay
    count = load_checkpoint(snapshot)["replay_count"]
    if count > len(replay):
        raise ValueError(f"{snapshot} saw {count} transitions, {last} holds only {len(replay)}")
    return replay[:count]


def _deterministic_sac_policy(path: str, env: gym.Env, device: str):
    space = env.observation_space  # the Box behind flat_observation
    space = space["observation"] if isinstance(space, gym.spaces.Dict) else space
    actor = load_sac_policy(path, space.shape[-1]).to(device)

    def deterministic(td):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(td)

    return deterministic


def _check_policy_task(checkpoint: dict, path: str, task: str) -> None:
    """Refuse a MODIP checkpoint trained on another task, by name: shapes alone fail late (a
    matmul error) or not at all (HalfCheetah and Walker2d are both 17/6)."""
    trained_on = checkpoint.get("config", {}).get("task", {}).get("name")
    if trained_on not in (None, task):  # None: not ours, load_policy says so
        raise ValueError(f"policy={path} is a checkpoint of task {trained_on}, not of task {task}")


def make_behaviour_policy(
    policy: str, env: gym.Env, *, task: str, seed: int = 0, device: str = "cpu"
) -> tuple[Policy, Callable[[], None]]:
    """``"random"``, a checkpoint path or ``"sac:<path>"`` -> (act(observation) -> action,
    start_episode()); a MODIP checkpoint must have been trained on ``task``."""
    if policy == "random":
        return random_policy(env.action_space, seed)
    path = policy.removeprefix("sac:")
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"policy={policy!r} is neither 'random' nor a checkpoint file (or sac:<file>)"
        )
    if path != policy:
        actor = _deterministic_sac_policy(path, env, device)
    else:
        _check_policy_task(load_checkpoint(policy), policy, task)
        actor = load_policy(policy, device)
    state = TensorDict(device=device)  # what the actor carries between steps of an episode

    def act(obs) -> np.ndarray:
        nonlocal state
        flat = flat_observation(obs, env.observation_space)
        state["observation"] = torch.as_tensor(flat, dtype=torch.float32, device=device)
        with torch.no_grad():
            state = actor(state)
        # A copy: DataCollector keeps references, and an actor may reuse its output buffer.
        return np.array(state.pop("action").cpu(), dtype=np.float32)

    def start_episode() -> None:
        nonlocal state
        state = TensorDict(device=device)

    return act, start_episode


def collect(
    task: str,
    dataset_id: str,
    episodes: int,
    *,
    policy: str = "random",
    action_noise: float = 0.0,
    seed: int = 0,
    root: str | Path | None = None,
    overwrite: bool = False,
    device: str = "cpu",
) -> Path:
    """Record ``episodes`` episodes of ``task`` with the behaviour policy ``policy`` (module
    docstring) into the Minari dataset ``dataset_id``
    (:func:`~torchrl_modip.data.recording.record_episodes`).

    Returns the dataset's directory. Raises DatasetError for a malformed id or (without
    ``overwrite``) one that already exists, ValueError for an unknown task, ``episodes < 1`` or
    ``action_noise < 0``, FileNotFoundError for a ``policy`` that is no file.
    """
    return record_episodes(
        task,
        dataset_id,
        episodes,
        lambda env: make_behaviour_policy(policy, env, task=task, seed=seed, device=device),
        label=policy,
        action_noise=action_noise,
        seed=seed,
        root=root,
        overwrite=overwrite,
    )


def collect_replay(
    task: str,
    dataset_id: str,
    replay: str | Path,
    *,
    upto: str | Path | None = None,
    root: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Record the replay buffer of a ``behaviour`` run (its ``last.pt``) as the Minari dataset
    ``dataset_id``, cut to the transitions collected until the snapshot ``upto`` when given:
    D4RL's medium-replay is ``upto=<run_dir>/return_<medium>.pt``. Nothing is re-run: these are
    the transitions the agent collected (random warm-up and exploration noise included)."""
    return record_transitions(
        task,
        dataset_id,
        lambda: replay_transitions(replay, upto),
        source=str(replay),
        algorithm_name=f"torchrl_modip.behaviour SAC replay buffer (upto={upto})",
        description=f"replay buffer of {replay} up to {upto or 'its end'}",
        root=root,
        overwrite=overwrite,
    )
