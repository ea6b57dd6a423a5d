"""Record a local Minari dataset from one of the project's tasks.

    python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> episodes=<n> \\
        [policy=random|<checkpoint>|sac:<checkpoint>] [action_noise=0] [seed=0] \\
        [root=<minari root>] [overwrite=false] [device=cpu]
    python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> \\
        replay=<run_dir>/last.pt [upto=<run_dir>/return_<t>.pt] [root=...] [overwrite=false]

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

``replay=<run_dir>/last.pt [upto=<run_dir>/return_<t>.pt]`` records no episodes: it stores the
replay buffer of a ``behaviour`` run, up to the transitions collected until snapshot ``upto``
(D4RL's ``medium-replay``), as a Minari dataset (``collect_replay``).

Recording is all or nothing: episodes are recorded into a hidden staging root inside the Minari
root (``.collect-<pid>-*``, invisible to Minari) and the finished dataset is moved under its id
at the end, swapped atomically with the old one under ``overwrite=true``. Interrupted
(SIGINT/SIGTERM: one line, exit 130/143), failed or out of room, nothing appears under the id
and an old dataset is left as it was. Room is checked before every episode against what the
episode will write (the HDF5 library crashes the process on a write to a full disk).

``action_noise=<std>`` adds Gaussian noise of that standard deviation to every action, clipped to
[-1, 1] (numpy generator seeded with ``[seed, 1]``): D4RL-style data from a deterministic policy
with some spread of actions and states.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from torchrl_modip.cli import boolean, parse_key_values
from torchrl_modip.runtime import RunStopped, keep_freed_memory
from torchrl_modip.training.recording import collect, collect_replay

# collect and collect_replay are the library's (training.recording), named here for scripts too.
__all__ = ["collect", "collect_replay", "main", "parse_args"]

USAGE = (
    "usage: python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> "
    "episodes=<n> [policy=random|<checkpoint>|sac:<checkpoint>] [action_noise=0] [seed=0] "
    "[root=<minari root>] [overwrite=false] [device=cpu]\n"
    "       python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> "
    "replay=<run_dir>/last.pt [upto=<run_dir>/return_<t>.pt] [root=...] [overwrite=false]"
)


_ARGS: dict[str, Callable[[str], object]] = {
    "task": str,
    "dataset_id": str,
    "episodes": int,
    "policy": str,
    "action_noise": float,
    "seed": int,
    "root": str,
    "overwrite": boolean,
    "device": str,
    "replay": str,
    "upto": str,
}
_REQUIRED = ("task", "dataset_id", "episodes")
_REPLAY_ARGS = ("task", "dataset_id", "replay", "upto", "root", "overwrite")


def parse_args(argv: Sequence[str]) -> dict[str, object]:
    """``key=value`` arguments -> keyword arguments; ValueError names the bad one."""
    if not any(arg.startswith("replay=") for arg in argv):
        kwargs = parse_key_values(argv, _ARGS, _REQUIRED)
        if "upto" in kwargs:
            raise ValueError("upto= goes with replay=<last.pt>")
        return kwargs
    kwargs = parse_key_values(argv, _ARGS, ("task", "dataset_id"))
    extra = [key for key in kwargs if key not in _REPLAY_ARGS]
    if extra:
        raise ValueError(f"replay= records stored transitions; drop {', '.join(extra)}")
    return kwargs


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 on success, 2 with one ``collect: error: ...`` line on a usage or data error,
    1 on a failed write, 128 + the signal when stopped by SIGTERM/SIGINT (one line)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(arg in ("-h", "--help", "help") for arg in argv):
        print(f"{USAGE}\n\n{__doc__}")
        return 0
    keep_freed_memory()  # the planner's buffers are not page-faulted on every plan
    try:
        kwargs = parse_args(argv)
        if "replay" in kwargs:
            collect_replay(**kwargs)
        else:
            collect(**kwargs)
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"collect: error: {err} (see --help)", file=sys.stderr)
        return 2
    except RunStopped as stop:  # its line is printed
        return stop.code
    except OSError as err:  # a failed write (no space, no permission): nothing under the id
        print(f"collect: error: {err}; nothing was written under that id", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
