"""Does the planner pick better actions than its prior? Eq. (6) scores against true returns.

    python -m torchrl_modip.diagnose_planner checkpoint=<path> [states=40] [repeats=2]
        [tail=200] [every=25] [visit=policy|planner] [seed=0] [ceiling_sigma=0.01]
        [planner.<setting>=<value> ...]

Why: on hopper-medium the planner acted below one draw of its own DP prior (docs/results.md),
although with ``recipe=competent`` every candidate it ranks is a draw of that DP. So either its
scores do not rank the DP's draws by their true return, or MPPI's elite mean loses what the
ranking found. This measures both, on the MuJoCo tasks (their simulator state can be restored).

States are visited by the DP alone or, with ``visit=planner``, by the planner (episodes reset
with ``seed``, ``seed + 1``, ..., every ``every``-th step). At each, the acting DP draws the
planner's ``num_prior_samples`` proposals (``H`` = the planner's horizon actions each); each
is scored by Eq. (6) with the V terminal and with none, and its true return is measured: the
simulator state restored, the ``H`` actions executed, then the DP alone for ``tail`` steps,
discounted with the critic's gamma, averaged over ``repeats`` rollouts. The planner's own plan
built from exactly these proposals (MPPI's elite mean, cold start, per terminal; with the
configured ``num_elites`` and with all proposals as elites) is rolled out the same way.

Prints one JSON line. ``ceiling``: the within-state Spearman between each candidate's true
return and that of the same candidate with its actions perturbed by ``ceiling_sigma`` (every
candidate rolled out twice): how well any score could rank the candidates, given how much their
true returns change under a perturbation no model could resolve (0 skips it).
``prior_fallback_rate``: the share of states where the configured planner (terminal V) acted
with its prior's draw (``planner.prior_fallback``). Per terminal: ``spearman`` (within a state,
scores vs true returns, averaged over states; read it against ``ceiling``), ``gain_top`` (true
return of the top-scored candidate minus the mean over candidates, i.e. one draw of the DP),
``gain_plan`` (the same for the planner's plan) and ``gain_plan_all_elites`` (for its plan with
every proposal an elite, ``num_elites = N``); ``gain_best``: the best candidate's (an upper
bound, biased up by the rollouts' noise) and ``noise``/``spread``: the rollouts' standard error
against the candidates' spread. Per part of Eq. (6): the H-step rewards imagined vs executed,
and the terminal ``V(z_H)`` imagined vs ``V(h(s_H))`` at the reached state vs the tail's return
(Pearson pooled, and within a state).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from torchrl_modip.cli import positive_int, run_checkpoint_main
from torchrl_modip.envs import make_gym_env, task_info
from torchrl_modip.modules import get_chunk_policy
from torchrl_modip.stats import pearson, spearman
from torchrl_modip.training import load_agent

USAGE = (
    "usage: python -m torchrl_modip.diagnose_planner checkpoint=<path> [states=40] [repeats=2] "
    "[tail=200] [every=25] [visit=policy|planner] [seed=0] [ceiling_sigma=0.01] "
    "[planner.<setting>=<value> ...]"
)
_VISITS = ("policy", "planner")


def _visit_by(value: str) -> str:
    if value not in _VISITS:
        raise ValueError(f"expected one of {', '.join(_VISITS)}, got {value!r}")
    return value


_ARGS = {
    "checkpoint": str,
    "states": positive_int,
    "repeats": positive_int,
    "tail": int,
    "every": positive_int,
    "visit": _visit_by,
    "seed": int,
    "ceiling_sigma": float,
}
_TERMINALS = ("value", "none")
_ELITES = ("configured", "all")  # the planner's num_elites, and every proposal an elite
_PLANS = [(t, e) for t in _TERMINALS for e in _ELITES]  # rows after the candidates


class _Proposals:
    """A planner prior that proposes the chunks last set, so a planner plans from exactly these."""

    def __init__(self, chunk: int):
        self.chunk, self.chunks = chunk, None

    def sample_chunks(self, cond: torch.Tensor, num_samples: int) -> torch.Tensor:
        if num_samples != self.chunks.shape[-3]:
            raise ValueError(f"asked for {num_samples} proposals, holds {self.chunks.shape[-3]}")
        return self.chunks


class _Simulators:
    """``rows`` copies of a MuJoCo task's simulator that start from one saved state."""

    def __init__(self, task: str, rows: int):
        self.envs = [make_gym_env(task).unwrapped for _ in range(rows)]
        for env in self.envs:
            env.reset(seed=0)

    def restart(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        for env in self.envs:
            env.set_state(qpos, qvel)

    def step(self, actions: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step the rows still alive; returns rewards (0 where dead) and the observations."""
        rewards = np.zeros(len(self.envs))
        obs = []
        for i, (env, action) in enumerate(zip(self.envs, actions)):
            if alive[i]:
                o, rewards[i], terminated, _, _ = env.step(action)
                alive[i] = not terminated
                obs.append(o)
            else:
                obs.append(env._get_obs())
        return rewards, np.stack(obs)


class _Diagnosis:
    def __init__(self, agent, cfg, repeats: int, tail: int, ceiling_sigma: float = 0.0):
        self.agent, self.cfg, self.repeats, self.tail = agent, cfg, repeats, tail
        self.ceiling_sigma, self.rng = ceiling_sigma, np.random.default_rng(0)
        self.gamma = cfg.loss.gamma
        self.dp = get_chunk_policy(agent.acting_actor)
        self.horizon = cfg.planner.horizon
        self.n = cfg.planner.num_prior_samples
        if self.horizon > self.dp.chunk or self.n < 2:
            raise ValueError(
                f"needs planner.horizon <= the DP's chunk ({self.dp.chunk}) and "
                f"planner.num_prior_samples >= 2, got {self.horizon} and {self.n}"
            )
        self.sims = _Simulators(cfg.task.name, (self.n + len(_PLANS)) * repeats)
        # One planner per plan, all proposing the chunks set per state; the "configured" one of
        # each terminal also scores them (the proposals do not enter Eq. (6) without "q").
        self.proposals = _Proposals(self.horizon)
        self.planners = {}
        for terminal, elites in _PLANS:
            settings = {"planner.terminal": terminal}
            if terminal != "value":  # both read the V heads
                settings.update({"planner.pessimism": None, "planner.prior_fallback": None})
            if elites == "all":
                settings["planner.num_elites"] = cfg.planner.num_samples
            self.planners[terminal, elites] = agent.planner(
                cfg.replace(**settings).planner, exploration_std=0.0, prior=self.proposals
            )

    def _condition(self, obs: torch.Tensor) -> torch.Tensor:
        return self.agent.condition(self.agent.world_model.encode(obs), obs)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """The DP alone: the first action of one sampled chunk per row."""
        cond = self._condition(torch.as_tensor(obs, dtype=torch.float32))
        return self.dp.sample_chunks(cond, 1)[:, 0, 0].clamp(-1, 1).double().numpy()

    def rollouts(self, qpos, qvel, plans: np.ndarray) -> dict[str, np.ndarray]:
        """True returns of ``plans [M, H, A]`` from one state, ``[M, repeats]`` each part."""
        rows = np.repeat(plans, self.repeats, axis=0)
        self.sims.restart(qpos, qvel)
        alive = np.ones(len(rows), dtype=bool)
        head = np.zeros(len(rows))
        for k in range(self.horizon):
            reward, obs = self.sims.step(rows[:, k], alive)
            head += self.gamma**k * reward
        alive_h, obs_h = alive.copy(), obs
        tail = np.zeros(len(rows))
        for k in range(self.tail):
            if not alive.any():
                break
            reward, obs = self.sims.step(self.act(obs), alive)
            tail += self.gamma**k * reward
        with torch.no_grad():
            v_h = self.agent.critic.value(
                self.agent.world_model.encode(torch.as_tensor(obs_h, dtype=torch.float32))
            )
        shape = (len(plans), self.repeats)
        return {
            "head": head.reshape(shape),
            "tail": tail.reshape(shape),
            "alive": alive_h.reshape(shape),
            "v_reached": v_h.squeeze(-1).double().numpy().reshape(shape),
        }

    @torch.no_grad()
    def state(self, qpos, qvel, obs: np.ndarray) -> dict[str, np.ndarray]:
        obs_t = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        chunks = self.dp.sample_chunks(self._condition(obs_t), self.n).clamp(-1, 1)
        self.proposals.chunks = chunks[:, :, : self.horizon]
        scores = {
            t: self.planners[t, "configured"]
            .score(obs_t, self.proposals.chunks)[0]
            .double()
            .numpy()
            for t in _TERMINALS
        }
        plans = [self.planners[key].plan(obs_t)[1][0] for key in _PLANS]
        every = torch.cat([self.proposals.chunks[0], torch.stack(plans)]).double().numpy()
        true = self.rollouts(qpos, qvel, every)
        out = {"scores": scores, "true": true, "total": self._total(true)}
        if self.ceiling_sigma > 0:
            perturbed = every.copy()  # the plans' rows are rolled out again, unperturbed
            noise = self.ceiling_sigma * self.rng.standard_normal(perturbed[: self.n].shape)
            perturbed[: self.n] = np.clip(perturbed[: self.n] + noise, -1.0, 1.0)
            out["total_perturbed"] = self._total(self.rollouts(qpos, qvel, perturbed))[: self.n]
        return out

    def _total(self, true: dict[str, np.ndarray]) -> np.ndarray:
        return true["head"] + self.gamma**self.horizon * true["tail"]

    @property
    def prior_fallback_rate(self) -> float:
        planner = self.planners["value", "configured"]
        return float(planner.prior_fallback_count) / max(int(planner.plan_count), 1)


def _summary(results: list[dict], n: int, gamma_h: float) -> dict:
    out: dict = {}
    for t in _TERMINALS:
        rho, top = [], []
        plan = {e: [] for e in _ELITES}
        for r in results:
            g = r["total"][:n].mean(1)
            rho.append(spearman(r["scores"][t], g))
            top.append(g[np.argmax(r["scores"][t])] - g.mean())
            for e in _ELITES:
                plan[e].append(r["total"][n + _PLANS.index((t, e))].mean() - g.mean())
        out[t] = {
            "spearman": _over_states(rho),
            "gain_top": _mean_se(top),
            "gain_plan": _mean_se(plan["configured"]),
            "gain_plan_all_elites": _mean_se(plan["all"]),
        }
    candidates = [r["total"][:n] for r in results]  # [n, repeats] per state
    if "total_perturbed" in results[0]:
        out["ceiling"] = _over_states(
            [spearman(g.mean(1), r["total_perturbed"].mean(1)) for g, r in zip(candidates, results)]
        )
    out["gain_best"] = _mean_se([g.mean(1).max() - g.mean() for g in candidates])
    repeats = candidates[0].shape[1]
    out["noise"] = (
        float(np.mean([np.mean(g.std(1, ddof=1)) / np.sqrt(repeats) for g in candidates]))
        if repeats > 1
        else float("nan")
    )
    out["spread"] = float(np.mean([g.mean(1).std() for g in candidates]))
    out["dp_return"] = _mean_se([r["total"][:n].mean() for r in results])
    # Eq. (6) part by part (true parts averaged over repeats), per state
    imagined_r = [r["scores"]["none"] for r in results]
    imagined_v = [(r["scores"]["value"] - r["scores"]["none"]) / gamma_h for r in results]
    true_r = [r["true"]["head"][:n].mean(1) for r in results]
    reached_v = [r["true"]["v_reached"][:n].mean(1) for r in results]
    tail = [r["true"]["tail"][:n].mean(1) for r in results]
    out["rewards"] = _compare(imagined_r, true_r)
    out["terminal_vs_reached"] = _compare(imagined_v, reached_v)
    out["terminal_vs_tail"] = _compare(imagined_v, tail)
    out["reached_vs_tail"] = _compare(reached_v, tail)
    out["fell_within_h"] = float(np.mean([1 - r["true"]["alive"][:n].mean() for r in results]))
    return out


def _over_states(correlations: Sequence[float]) -> float:
    """A per-state correlation averaged over the states where it is defined (NaN if none)."""
    x = np.asarray(correlations, dtype=float)
    return float(x[~np.isnan(x)].mean()) if not np.isnan(x).all() else float("nan")


def _mean_se(values: Sequence[float]) -> dict[str, float]:
    x = np.asarray(values, dtype=float)
    return {"mean": float(x.mean()), "se": float(x.std(ddof=1) / np.sqrt(len(x)))}


def _compare(estimate: list[np.ndarray], target: list[np.ndarray]) -> dict[str, float]:
    """Means and Pearson pooled over states and candidates, and ``pearson_within`` (within a
    state, averaged over states): the pooled one is mostly the states' differences, the
    within-state one is what ranking one state's candidates needs."""
    within = [pearson(e, t) for e, t in zip(estimate, target)]
    estimate, target = np.concatenate(estimate), np.concatenate(target)
    return {
        "estimate": float(estimate.mean()),
        "target": float(target.mean()),
        "pearson": pearson(estimate, target),
        "pearson_within": _over_states(within),
    }


def _visit(diag: _Diagnosis, by: str, states: int, every: int, seed: int) -> list[tuple]:
    """``states`` simulator states (qpos, qvel, obs) along episodes of the DP alone (``by``
    ``"policy"``) or of the planner (``"planner"``, closed loop with its warm start)."""
    env = make_gym_env(diag.cfg.task.name).unwrapped
    planner = diag.agent.planner(diag.cfg.planner, exploration_std=0.0)
    visited, episode = [], 0
    while len(visited) < states:
        torch.manual_seed(seed + episode)
        obs, _ = env.reset(seed=seed + episode)
        plan = None
        for step in range(diag.cfg.task.max_episode_steps):
            if step % every == 0:
                visited.append((env.data.qpos.copy(), env.data.qvel.copy(), obs.copy()))
                if len(visited) == states:
                    break
            if by == "planner":
                action, plan = planner.plan(torch.as_tensor(obs[None], dtype=torch.float32), plan)
                action = action[0].double().numpy()
            else:
                action = diag.act(obs[None])[0]
            obs, _, terminated, _, _ = env.step(action)
            if terminated:
                break
        episode += 1
    return visited


def run(
    checkpoint: str,
    *,
    states: int = 40,
    repeats: int = 2,
    tail: int = 200,
    every: int = 25,
    visit: str = "policy",
    seed: int = 0,
    ceiling_sigma: float = 0.01,
    planner: dict | None = None,
) -> dict:
    _visit_by(visit)
    if tail < 0:
        raise ValueError(f"tail must be >= 0, got {tail}")
    if ceiling_sigma < 0:
        raise ValueError(f"ceiling_sigma must be >= 0, got {ceiling_sigma}")
    agent, cfg = load_agent(checkpoint, "cpu")
    cfg = cfg.replace(**(planner or {}))
    if task_info(cfg.task.name).suite != "mujoco":
        raise ValueError(
            f"diagnose_planner restores MuJoCo simulator states: it runs on the D4RL MuJoCo "
            f"tasks (hopper, halfcheetah, walker2d), not {cfg.task.name!r}"
        )
    diag = _Diagnosis(agent, cfg, repeats, tail, ceiling_sigma)
    visited = _visit(diag, visit, states, every, seed)
    results = []
    for i, (qpos, qvel, obs) in enumerate(tqdm(visited, desc="states")):
        torch.manual_seed(seed + 100_003 * (i + 1))
        results.append(diag.state(qpos, qvel, obs))
    return {
        "checkpoint": str(checkpoint),
        "task": cfg.task.name,
        "states": len(results),
        "candidates": diag.n,
        "horizon": diag.horizon,
        "repeats": repeats,
        "tail": tail,
        "visit": visit,
        "planner": planner or {},
        "ceiling_sigma": ceiling_sigma,
        "prior_fallback_rate": diag.prior_fallback_rate,
        **_summary(results, diag.n, cfg.loss.gamma**diag.horizon),
    }


def main(argv: Sequence[str] | None = None) -> int:
    return run_checkpoint_main(
        "diagnose_planner", argv, usage=USAGE, doc=__doc__, types=_ARGS, run=run
    )


if __name__ == "__main__":
    sys.exit(main())
