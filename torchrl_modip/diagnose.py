"""Does a saved critic rank the offline data's states yet? V(h(s)) against discounted returns.

    python -m torchrl_modip.diagnose checkpoint=<path> [states=20000] [seed=0] [device=cpu]

Why: the planner scores candidates with Eq. (6), whose terminal ``gamma^H V(z_H)`` outweighs
H predicted rewards by far; a critic that does not yet rank states by their return makes that
term noise, and the planner then acts worse than its own prior. On hopper-medium the quick
preset's 3k pretraining updates left V uncorrelated with the returns (Spearman -0.03), 20k
gave 0.76 (docs/history.md, "2.1 After pretraining").

For up to ``states`` states of the checkpoint's offline dataset (drawn with ``seed``), it
compares ``min_j V_j(h(s))`` (the planner's terminal value) and ``Q(h(s), a)`` with the
discounted Monte-Carlo return of the rest of the episode. States whose episode was truncated
(not terminated) within ``log(0.05) / log(gamma)`` steps are left out: their return misses a
tail worth more than 5 %. Prints one JSON line: the counts, the means and the rank (Spearman)
and linear (Pearson) correlations (for V_β too, with a V_β head). With a termination head,
also how often it predicts the termination one imagined step ahead (``next(h(s), a)``) at
every terminal step of the data (``recall``) and at the sampled states that did not terminate
(``false_alarm``).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence

import numpy as np
import torch

from torchrl_modip.cli import parse_key_values, positive_int, run_main
from torchrl_modip.stats import pearson, spearman
from torchrl_modip.training import load_agent
from torchrl_modip.training.tasks import load_task_dataset

USAGE = (
    "usage: python -m torchrl_modip.diagnose checkpoint=<path> [states=20000] [seed=0] [device=cpu]"
)
_ARGS: dict[str, Callable[[str], object]] = {
    "checkpoint": str,
    "states": positive_int,
    "seed": int,
    "device": str,
}


def discounted_returns(
    reward: np.ndarray, done: np.ndarray, terminated: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per step of a flat episode-ordered dataset: the discounted return to the episode's end,
    and whether it is complete (the episode terminated, or its truncation is far enough)."""
    margin = math.ceil(math.log(0.05) / math.log(gamma)) if gamma < 1 else len(reward)
    returns = np.zeros(len(reward))
    complete = np.zeros(len(reward), dtype=bool)
    running, to_end, truncated = 0.0, 0, True
    for t in range(len(reward) - 1, -1, -1):
        if done[t] or t == len(reward) - 1:
            running, to_end, truncated = 0.0, 0, not terminated[t]
        running = reward[t] + gamma * running
        to_end += 1
        returns[t], complete[t] = running, not truncated or to_end > margin
    return returns, complete


def _correlations(target: np.ndarray, estimate: np.ndarray) -> dict[str, float]:
    return {
        "spearman": spearman(target, estimate),
        "pearson": pearson(target, estimate),
        "mean": float(estimate.mean()),
    }


@torch.no_grad()
def run(checkpoint: str, *, states: int = 20_000, seed: int = 0, device: str = "cpu") -> dict:
    """The critic of ``checkpoint`` against its dataset's returns; the JSON-ready summary."""
    agent, cfg = load_agent(checkpoint, device)
    data = load_task_dataset(cfg.task)
    returns, complete = discounted_returns(
        data["next", "reward"].reshape(-1).double().numpy(),
        data["next", "done"].reshape(-1).numpy(),
        data["next", "terminated"].reshape(-1).numpy(),
        cfg.loss.gamma,
    )
    candidates = np.flatnonzero(complete)
    if len(candidates) < 2:
        raise ValueError(f"{cfg.task.dataset}: fewer than 2 states with a complete return")
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(candidates, min(states, len(candidates)), replace=False))
    steps = data[torch.as_tensor(idx)]
    z = agent.world_model.encode(steps["observation"].to(device))
    value = agent.critic.value(z).squeeze(-1).double().cpu().numpy()
    q = agent.critic.q(z, steps["action"].to(device)).squeeze(-1).double().cpu().numpy()
    target = returns[idx]
    summary = {
        "checkpoint": str(checkpoint),
        "dataset": cfg.task.dataset,
        "states": len(idx),
        "return_mean": float(target.mean()),
        "return_std": float(target.std()),
        "value": _correlations(target, value),
        "q": _correlations(target, q),
    }
    if agent.critic.has_behaviour_value:
        behaviour = agent.critic.behaviour_value(z).squeeze(-1).double().cpu().numpy()
        summary["behaviour_value"] = _correlations(target, behaviour)
    if agent.world_model.termination_head is not None:
        summary["termination"] = _termination_rates(agent.world_model, data, idx, device)
    return summary


def _termination_rates(world_model, data, idx: np.ndarray, device: str) -> dict[str, float]:
    """The termination head one imagined step ahead, at the terminal steps and the others."""
    terminated = data["next", "terminated"].reshape(-1).numpy()
    ends, others = np.flatnonzero(terminated), idx[~terminated[idx]]

    def rate(rows: np.ndarray) -> float:
        if len(rows) == 0:
            return float("nan")
        steps = data[torch.as_tensor(rows)]
        z = world_model.encode(steps["observation"].to(device))
        return float(
            world_model.terminates(world_model.next(z, steps["action"].to(device))).float().mean()
        )

    return {"terminal_steps": len(ends), "recall": rate(ends), "false_alarm": rate(others)}


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(
        "diagnose",
        argv,
        usage=USAGE,
        doc=__doc__,
        parse=lambda args: parse_key_values(args, _ARGS, ("checkpoint",)),
        run=lambda kwargs: run(**kwargs),
    )


if __name__ == "__main__":
    sys.exit(main())
