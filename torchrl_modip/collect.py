"""Record a local Minari dataset from one of the project's tasks.

    python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> episodes=<n> \\
        [policy=random|<checkpoint>|sac:<checkpoint>] [action_noise=0] [seed=0] \\
        [root=<minari root>] [overwrite=false] [device=cpu]

Why: without network there is no D4RL download, so the project makes its own data. Episodes are
recorded by Minari's ``DataCollector`` around the task's gymnasium env (``envs.make_gym_env``,
the env behind ``make_env``) and saved with ``create_dataset`` into the Minari root (``root=``,
else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``). The result is an ordinary Minari
dataset in the same layout as Minari's own (kitchen keeps its Dict observations, like
``D4RL/kitchen``), read by ``torchrl_modip.data.load_minari`` or by Minari itself. Episode ``i``
is reset with seed ``seed + i``, so every episode is reproducible on its own.

Behaviour policies (``policy=``):

- ``random`` (default): actions uniform in [-1, 1] from a numpy generator seeded with ``seed``.
- ``<checkpoint path>``: a trained agent, ``torchrl_modip.training.load_policy(path, device)``
  (MODIP's planner), called under ``torch.no_grad()`` on a TensorDict holding the flat
  ``"observation"`` that ``make_env`` would give; keys it writes besides ``"action"`` (the
  planner's warm-start plan) are carried to the next step of the episode.
- ``sac:<checkpoint path>``: a SAC behaviour policy of ``python -m torchrl_modip.behaviour``
  (``last.pt`` or a ``return_<t>.pt`` snapshot), acting deterministically (``tanh(loc)``, the
  policy its evaluation scored), through the same path as a MODIP checkpoint.

``action_noise=<std>`` adds Gaussian noise of that standard deviation to every action, clipped to
[-1, 1] (numpy generator seeded with ``[seed, 1]``): D4RL-style data from a deterministic policy
with some spread of actions and states.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from torchrl_modip.cli import parse_key_values
from torchrl_modip.data.errors import DatasetError
from torchrl_modip.data.loaders import flat_observation, minari_root, parse_minari_id
from torchrl_modip.envs import make_gym_env
from torchrl_modip.runtime import keep_freed_memory

USAGE = (
    "usage: python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> "
    "episodes=<n> [policy=random|<checkpoint>|sac:<checkpoint>] [action_noise=0] [seed=0] "
    "[root=<minari root>] [overwrite=false] [device=cpu]"
)

Policy = Callable[[object], np.ndarray]  # raw gymnasium observation -> action


def _load_sac_policy(path: str, device: str) -> Callable:
    from torchrl_modip.behaviour import load_sac_policy  # entry point: imports point downward

    actor = load_sac_policy(path).to(device)

    def deterministic(td):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(td)

    return deterministic


def make_behaviour_policy(
    policy: str, env: gym.Env, *, seed: int = 0, device: str = "cpu"
) -> tuple[Policy, Callable[[], None]]:
    """``"random"``, a checkpoint path or ``"sac:<path>"`` -> (act(observation) -> action,
    start_episode())."""
    if policy == "random":
        rng, shape = np.random.default_rng(seed), env.action_space.shape
        return (lambda obs: rng.uniform(-1.0, 1.0, shape).astype(np.float32)), (lambda: None)
    path = policy.removeprefix("sac:")
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"policy={policy!r} is neither 'random' nor a checkpoint file (or sac:<file>)"
        )
    if path != policy:
        actor = _load_sac_policy(path, device)
    else:
        try:
            from torchrl_modip.training import load_policy  # entry point: imports point downward
        except ImportError as err:
            raise ImportError(
                f"policy=<checkpoint> needs torchrl_modip.training.load_policy ({err}); "
                "use policy=random"
            ) from err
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


def with_action_noise(act: Policy, std: float, seed: int) -> Policy:
    """``act`` plus N(0, std^2) noise per action dimension, clipped to [-1, 1]."""
    if std == 0:
        return act
    rng = np.random.default_rng([seed, 1])  # not the random policy's stream

    def noisy(obs) -> np.ndarray:
        action = act(obs)
        return np.clip(action + rng.normal(0.0, std, action.shape), -1.0, 1.0).astype(np.float32)

    return noisy


def _check_action_space(space: gym.Space, task: str) -> None:
    if not (
        isinstance(space, gym.spaces.Box) and np.all(space.low == -1) and np.all(space.high == 1)
    ):
        raise ValueError(f"task {task}: the gymnasium action space {space} is not [-1, 1]")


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
    """Record ``episodes`` episodes of ``task`` into the Minari dataset ``dataset_id``.

    Returns the dataset's directory. Raises DatasetError for a malformed id or (without
    ``overwrite``) one that already exists, ValueError for an unknown task, ``episodes < 1`` or
    ``action_noise < 0``.
    """
    if parse_minari_id(dataset_id)[0] is None:
        raise DatasetError(
            repr(dataset_id),
            "has no namespace",
            fix="Use namespace/name-vN, e.g. local/hopper/random-v0.",
        )
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    with minari_root(root):
        path = minari.storage.get_dataset_path(dataset_id)
        if path.exists():
            if not overwrite:
                raise DatasetError(
                    f"Minari dataset '{dataset_id}' ({path})",
                    "already exists",
                    fix="Pick another name or version, or pass overwrite=true to replace it.",
                )
            minari.delete_dataset(dataset_id)
        env = make_gym_env(task)
        _check_action_space(env.action_space, task)
        act, start_episode = make_behaviour_policy(policy, env, seed=seed, device=device)
        act = with_action_noise(act, action_noise, seed)
        collector = minari.DataCollector(env)
        steps = 0
        try:
            for i in tqdm(range(episodes), desc=f"collect {task}", unit="episode"):
                obs, _ = collector.reset(seed=seed + i)
                start_episode()
                done = False
                while not done:
                    obs, _, terminated, truncated, _ = collector.step(act(obs))
                    done, steps = terminated or truncated, steps + 1
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Minari nags about optional metadata
                collector.create_dataset(
                    dataset_id=dataset_id,
                    algorithm_name=f"torchrl_modip.collect policy={policy} "
                    f"action_noise={action_noise}",
                    author="torchrl_modip",
                    code_permalink="torchrl_modip/collect.py",
                    description=f"{episodes} episodes of {task}, policy {policy}, "
                    f"action noise std {action_noise}, seed {seed}",
                )
        finally:
            collector.close()
    print(f"wrote {episodes} episodes ({steps} steps) of {task} to {path} (id {dataset_id})")
    return path


def _bool(value: str) -> bool:
    if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(f"expected true or false, got {value!r}")
    return value.lower() in ("true", "1", "yes")


_ARGS: dict[str, Callable[[str], object]] = {
    "task": str,
    "dataset_id": str,
    "episodes": int,
    "policy": str,
    "action_noise": float,
    "seed": int,
    "root": str,
    "overwrite": _bool,
    "device": str,
}
_REQUIRED = ("task", "dataset_id", "episodes")


def parse_args(argv: Sequence[str]) -> dict[str, object]:
    """``key=value`` arguments -> keyword arguments; ValueError names the bad one."""
    return parse_key_values(argv, _ARGS, _REQUIRED)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 on success, 2 with one ``collect: error: ...`` line on a usage or data error."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(arg in ("-h", "--help", "help") for arg in argv):
        print(f"{USAGE}\n\n{__doc__}")
        return 0
    keep_freed_memory()  # the planner's buffers are not page-faulted on every plan
    try:
        collect(**parse_args(argv))
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"collect: error: {err} (see --help)", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
