"""The comparison grid: BC, MODIP (planner and policy only), BC continued, MLP prior, RLPD,
DSRL and PA-RL x seeds, one task.

    python benchmarks/compare.py grid=<grid.yaml> [key=value ...]
    python benchmarks/compare.py task=hopper dataset=local/hopper/medium-v0 seeds=[0,1,2] \\
        total_steps=20000 eval_every=5000 grid_dir=runs/compare/hopper-medium
    python benchmarks/compare.py grid=<grid.yaml> mode=report      # redraw from finished runs
    python benchmarks/compare.py grid=<grid.yaml> mode=reread      # final checkpoints, 50 episodes

Keys (``GridConfig``; a ``grid=`` YAML file gives them as a mapping, ``key=value`` arguments
override it; values are read as YAML, so ``seeds=[0,1,2]``): ``task``, ``dataset``,
``dataset_kind``, ``dataset_root`` (default: the task's own data and loader), ``seeds``,
``methods`` (any of ``modip``, ``bc_continued``, ``prior_mlp``, ``rlpd``, ``dsrl``, ``parl``,
and ``tdmpc2``, which runs only where ``methods`` names it),
``total_steps`` (the online env-step budget of every method: MODIP's ``online.total_steps``,
the baselines' ``total_steps``), ``eval_every``, ``eval_episodes``, ``last_evals`` (the
table's second read-out: each seed's mean over its last ``last_evals`` evaluations),
``max_episode_steps`` (default: the task's), ``modip``, ``rlpd``, ``dsrl`` and ``parl`` (lists
of extra ``key=value`` arguments for those entry points; a list given replaces the default
one, ``GridConfig``), ``grid_dir``,
``results_dir``, ``dataset_fingerprint``, ``mode`` (``run``, ``report`` or ``reread``),
``reread_episodes``, ``reread_seed`` and ``reread_num_envs`` (``torchrl_modip.evaluate``'s
``num_envs``; default: the run's).

A grid longer than one machine's life: with ``results_dir`` each finished run's results are
copied there (a few kB, to commit), stamped with the fingerprint of the data it was made on
(``torchrl_modip.data.dataset_fingerprint``), and count as finished wherever the run directory
is gone. Before any run the grid reads its dataset and refuses one whose fingerprint is not
``dataset_fingerprint`` or not that of every kept result: results on other data (a dataset
remade by a behaviour policy that took another course) are not these results.

Why here and not in the package: it drives ``examples/modip_d4rl.py``, which is not installed
with the library, and it is an experiment, not a part to compose.

What it does: each (method, seed) is one subprocess with its own run directory
``<grid_dir>/<method>-s<seed>`` (output in its ``grid.log``):

- ``modip`` is one run of ``examples/modip_d4rl.py``; it gives BC (the pretrained DP), the
  MODIP planner and the fine-tuned DP alone;
- ``bc_continued`` is the same with ``ablation=bc_continued``: the DP keeps behaviour-cloning
  the offline data for as many updates as MODIP distils, the control the DP alone must beat;
  it is reported by its DP alone and by its planner (MODIP without distillation). It starts
  from the ``modip`` run's model stage of the same seed (``init_from``) when that exists, so
  both share one pretraining (and the same BC);
- ``prior_mlp`` is the same with ``ablation=prior_mlp`` (the Gaussian MLP prior, paper
  Table 2), reported by its planner; it starts from the ``modip`` run's model stage too (the
  model stage never calls the actor), so only the prior differs;
- ``tdmpc2`` is the same with ``ablation=tdmpc2`` (TD-MPC2 from the same pretraining, Table 1:
  a Gaussian prior of single actions trained by TD-MPC2's objective, the Q terminal and
  policy-coupled targets), reported by its planner; its model stage trains on policy-coupled
  targets, so it pretrains on its own with the grid's ``modip`` settings (a run started from
  another model stage must share its loss settings);
- ``rlpd`` is ``python -m torchrl_modip.baselines.rlpd`` (random networks, the offline data in
  its replay);
- ``dsrl`` and ``parl`` are ``python -m torchrl_modip.baselines.dsrl`` / ``.parl`` started from
  the ``modip`` run's BC of the same seed (``init_from=<modip run>/checkpoints/last.pt``, whose
  frozen BC actor and encoder they read), so every DP-based method starts from one BC.

A method that starts from the ``modip`` run (``bc_continued``, ``prior_mlp``, ``dsrl``,
``parl``) does not start without it: when that run's checkpoint is absent the run is not
launched and fails with one line naming the file (run ``modip`` for that seed first), instead
of pretraining afresh. Each launch records what it starts from in ``<run dir>/init_from.json``:
``{"path", "fingerprint"}`` (of the model stage's networks for ``bc_continued`` and
``prior_mlp``; of the BC DP and its encoder for ``dsrl`` and ``parl``, as their own results
say) or ``"none"`` (``modip``, ``rlpd``); the results kept in ``results_dir`` carry it as
``init_from``.

Every method gets the same data (never downloaded, never a recorded fallback), budget, episode
length and evaluation (``eval_episodes`` deterministic episodes, reset seeds
``seed + 10000 + i``). A run is finished when its ``results.json`` has an evaluation at
``total_steps``; a rerun of the grid skips finished runs and resumes the others from their
checkpoints; SIGTERM to the grid is passed on to the running run (it checkpoints) and starts
no further one. Then, from the finished runs, it writes ``<grid_dir>/table.md`` (mean ± sample std
over seeds of the final metric per method, BC included, and of each seed's mean over its last
``last_evals`` evaluations), ``<grid_dir>/<task>.png`` (metric vs env steps, a band of ± one
std over seeds per method, BC as a horizontal line) and ``<grid_dir>/summary.json``. Exit
status: 0 when every run finished, 1 when some did not (the table then says which are
missing), 2 on a bad argument.

``mode=reread``: ten evaluation episodes per point swing too widely to rank methods on a
sparse task (docs/results.md), so each finished run's final checkpoint is read again
over ``reread_episodes`` episodes on reset seeds ``reread_seed + i`` that no run saw, the same
for every run, in each of its method's modes (``torchrl_modip.evaluate``; the BC policy of
``modip`` and ``prior_mlp`` runs too). Each read-out is kept beside the run and in
``results_dir/reread/`` (stamped like the results), and is not read again; ``table.md`` then
gets a second table: per seed, mean ± std, and the paired difference to BC of the same seed
(mean ± standard error over seeds). The baselines' checkpoints (RLPD, DSRL, PA-RL) are not
MODIP agents and are not re-read.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import yaml
from tensordict import TensorDict

from torchrl_modip.baselines.online import default_task
from torchrl_modip.baselines.pretrained import load_pretrained_dp
from torchrl_modip.data import dataset_fingerprint
from torchrl_modip.training.checkpoint import load_checkpoint
from torchrl_modip.training.config import TaskConfig
from torchrl_modip.training.outputs import CHECKPOINT, PRETRAINED_CHECKPOINT, write_json
from torchrl_modip.training.tasks import load_task_dataset

ROOT = Path(__file__).resolve().parent.parent
MODIP_SCRIPT = ROOT / "examples" / "modip_d4rl.py"


@dataclass(frozen=True)
class Method:
    """How a method runs (``entry``: ``modip`` or a baseline of ``BASELINES``, MODIP's
    ``ablation``), which of
    its ``results.json`` history keys are reported, under which label, and which method's run
    of the same seed it starts from, after that run's model stage (``init_from``)."""

    entry: str
    ablation: str | None
    curves: tuple[tuple[str, str], ...]
    pretrained_by: str | None = None
    # mode=reread reads the curves' modes and these (label, torchrl_modip.evaluate mode) too
    reread_also: tuple[tuple[str, str], ...] = ()

    @property
    def reread(self) -> tuple[tuple[str, str], ...]:
        """What ``mode=reread`` evaluates: (label, mode); none for a baseline (not a MODIP
        agent)."""
        return (*self.reread_also, *self.curves) if self.entry == "modip" else ()


BC_LABEL = "BC (pretrained DP)"
METHODS = {
    "modip": Method(
        "modip",
        "none",
        (("MODIP (planner)", "planner"), ("MODIP (policy only)", "policy")),
        reread_also=((BC_LABEL, "bc"),),
    ),
    # The DP-alone control: BC trained as long as MODIP distils, in the same pipeline.
    "bc_continued": Method(
        "modip",
        "bc_continued",
        (("BC continued (policy only)", "policy"), ("MODIP, no distillation (planner)", "planner")),
        pretrained_by="modip",  # the same world model, critic and BC start as MODIP's run
    ),
    # The same world model and critic as MODIP's run, a Gaussian MLP prior in place of the DP.
    "prior_mlp": Method(
        "modip",
        "prior_mlp",
        (("MLP prior (planner)", "planner"),),
        pretrained_by="modip",
        reread_also=(("MLP prior: its Gaussian BC", "bc"), ("MLP prior: actor alone", "policy")),
    ),
    # Table 1's TD-MPC2: MODIP's pipeline and sizes, TD-MPC2's prior, objective, terminal, targets.
    "tdmpc2": Method(
        "modip",
        "tdmpc2",
        (("TD-MPC2 (planner)", "planner"),),
        reread_also=(("TD-MPC2: its Gaussian BC", "bc"), ("TD-MPC2: prior alone", "policy")),
    ),
    "rlpd": Method("rlpd", None, (("RLPD", "policy"),)),
    # The diffusion-policy peers, from the same BC as MODIP's run (its frozen BC actor).
    "dsrl": Method("dsrl", None, (("DSRL", "policy"),), pretrained_by="modip"),
    "parl": Method("parl", None, (("PA-RL", "policy"),), pretrained_by="modip"),
}
BASELINES = ("rlpd", "dsrl", "parl")  # entry points python -m torchrl_modip.baselines.<name>


@dataclass(frozen=True)
class GridConfig:
    """One task's grid (see the module docstring for each key)."""

    task: str = "hopper"
    dataset: str | None = None
    dataset_kind: str | None = None
    dataset_root: str | None = None
    seeds: tuple[int, ...] = (0, 1, 2)
    # tdmpc2 only where named: the grids whose results are kept ran without it
    methods: tuple[str, ...] = tuple(m for m in METHODS if m != "tdmpc2")
    total_steps: int = 20_000
    eval_every: int = 5_000
    eval_episodes: int = 10
    last_evals: int = 2
    max_episode_steps: int | None = None
    # MODIP and the MLP prior: the quick sizes, 20k model updates (on hopper the critic ranks the
    # data's states after 20k, not after the preset's 3k; docs/history.md "2.1 After
    # pretraining"), competent data.
    modip: tuple[str, ...] = ("preset=quick", "recipe=competent", "offline.model_steps=20000")
    # The baselines at their own recipes (their entry points' defaults; RLPD's and DSRL's UTD 10).
    rlpd: tuple[str, ...] = ()
    dsrl: tuple[str, ...] = ()
    parl: tuple[str, ...] = ()
    grid_dir: str = "runs/compare"
    # A folder to commit: each finished run's results.json (a few kB) stamped with the data's
    # fingerprint, so a grid too long for one machine is finished on others (docs/results.md).
    results_dir: str | None = None
    dataset_fingerprint: str | None = None  # refuse other data than the grid's results were on
    mode: str = "run"
    # mode=reread: episodes per final checkpoint and mode, on reset seeds no run evaluates
    reread_episodes: int = 50
    reread_seed: int = 50_000
    reread_num_envs: int | None = None

    def check(self) -> None:
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown methods {unknown} (known: {list(METHODS)})")
        if self.mode not in ("run", "report", "reread"):
            raise ValueError(f"mode must be run, report or reread, got {self.mode!r}")
        if not self.seeds:
            raise ValueError("seeds is empty")
        counts = {"total_steps": self.total_steps, "eval_every": self.eval_every}
        counts.update(eval_episodes=self.eval_episodes, max_episode_steps=self.max_episode_steps)
        counts.update(last_evals=self.last_evals, reread_episodes=self.reread_episodes)
        counts.update(reread_seed=self.reread_seed)
        for name, value in {**counts, **{f"seed {s!r}": s for s in self.seeds}}.items():
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"{name} must be an integer, got {value!r}")
        for name in ("last_evals", "reread_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")

    def run_dir(self, method: str, seed: int) -> Path:
        return Path(self.grid_dir) / f"{method}-s{seed}"

    def task_config(self) -> TaskConfig:
        """The task with the grid's data and episode length (never downloads)."""
        return default_task(
            self.task,
            dataset=self.dataset,
            dataset_kind=self.dataset_kind,
            dataset_root=self.dataset_root,
            max_episode_steps=self.max_episode_steps,
        )

    def archived(self, method: str, seed: int) -> Path | None:
        """Where the run's results are kept in ``results_dir`` (None without one)."""
        return Path(self.results_dir) / f"{method}-s{seed}.json" if self.results_dir else None

    @property
    def reread_settings(self) -> dict[str, int]:
        """What a kept re-read records and must match to count for this grid."""
        return {"episodes": self.reread_episodes, "seed": self.reread_seed}

    def reread_paths(self, method: str, seed: int, mode: str) -> list[Path]:
        """Where one re-read is written: beside the run, and kept in ``results_dir/reread``."""
        paths = [self.run_dir(method, seed) / "reread" / f"{mode}.json"]
        if self.results_dir:
            paths.append(Path(self.results_dir) / "reread" / f"{method}-s{seed}-{mode}.json")
        return paths


def parse_grid(argv: Sequence[str]) -> GridConfig:
    """``grid=<yaml>`` then ``key=value`` overrides -> a checked ``GridConfig``; ValueError
    names an unknown key or a bad value."""
    known = {f.name for f in fields(GridConfig)}
    values: dict = {}
    for arg in argv:
        key, sep, text = arg.partition("=")
        if not sep:
            raise ValueError(f"expected key=value, got {arg!r}")
        if key == "grid":
            loaded = yaml.safe_load(Path(text).read_text()) or {}
            if not isinstance(loaded, dict):
                raise ValueError(f"{text}: expected a mapping of grid keys")
            values.update(loaded)
        else:
            values[key] = yaml.safe_load(text)
    bad = sorted(set(values) - known)
    if bad:
        raise ValueError(f"unknown grid keys {bad} (keys: {sorted(known)})")
    for key in ("seeds", "methods", "modip", *BASELINES):
        if key in values:
            value = values[key]
            values[key] = tuple(value) if isinstance(value, list) else (value,)
    cfg = GridConfig(**values)
    task = cfg.task_config()
    cfg = replace(
        cfg,
        dataset=task.dataset,
        dataset_kind=task.dataset_kind,
        max_episode_steps=task.max_episode_steps,
    )
    cfg.check()
    return cfg


def init_source(cfg: GridConfig, method: str, seed: int) -> Path | None:
    """The checkpoint of the ``modip`` run of ``seed`` that ``method`` starts from (None: it
    starts on its own, or resumes its own checkpoint); ValueError when it is absent."""
    spec, run_dir = METHODS[method], cfg.run_dir(method, seed)
    if spec.pretrained_by is None or (spec.entry == "modip" and (run_dir / CHECKPOINT).is_file()):
        return None
    stage = CHECKPOINT if spec.entry in BASELINES else PRETRAINED_CHECKPOINT
    source = cfg.run_dir(spec.pretrained_by, seed) / stage
    if not source.is_file():
        raise ValueError(
            f"{method}-s{seed} starts from {source}, which does not exist: run method "
            f"{spec.pretrained_by} for seed {seed} first (its run directory is needed, not only "
            "its kept results)"
        )
    return source


def init_record(cfg: GridConfig, method: str, seed: int) -> dict | str:
    """What a launch starts from (module docstring): ``{"path", "fingerprint"}`` or ``"none"``."""
    source = init_source(cfg, method, seed)
    if source is None:
        return "none"
    if METHODS[method].entry in BASELINES:
        return load_pretrained_dp(source).init_from()
    agent = load_checkpoint(source)["agent"]
    return {"path": str(source), "fingerprint": dataset_fingerprint(TensorDict(agent, []))}


def command(cfg: GridConfig, method: str, seed: int) -> list[str]:
    """The subprocess command of one run, resuming it where its checkpoint allows; ValueError
    when the run it starts from is absent (:func:`init_source`)."""
    run_dir, spec = cfg.run_dir(method, seed), METHODS[method]
    source = init_source(cfg, method, seed)
    init = [] if source is None else [f"init_from={source}"]
    if spec.entry in BASELINES:
        root = [f"dataset_root={cfg.dataset_root}"] if cfg.dataset_root else []
        return [
            sys.executable,
            "-m",
            f"torchrl_modip.baselines.{spec.entry}",
            f"task={cfg.task}",
            f"dataset={cfg.dataset}",
            f"dataset_kind={cfg.dataset_kind}",
            *root,
            f"max_episode_steps={cfg.max_episode_steps}",
            f"seed={seed}",
            f"run_dir={run_dir}",
            f"total_steps={cfg.total_steps}",
            f"eval_every={cfg.eval_every}",
            f"eval_episodes={cfg.eval_episodes}",
            "progress=false",
            *init,
            *getattr(cfg, spec.entry),
            "resume=true",  # a fresh start when there is no checkpoint yet
        ]
    root = [f"task.dataset_root={cfg.dataset_root}"] if cfg.dataset_root else []
    # MODIP refuses resume=true without a checkpoint; with one it keeps the checkpoint's config.
    resume = (run_dir / CHECKPOINT).is_file()
    return [
        sys.executable,
        str(MODIP_SCRIPT),
        f"task={cfg.task}",
        f"task.dataset={cfg.dataset}",
        f"task.dataset_kind={cfg.dataset_kind}",
        *root,
        "task.download=false",
        "task.make_if_missing=false",
        f"task.max_episode_steps={cfg.max_episode_steps}",
        f"ablation={spec.ablation}",
        f"seed={seed}",
        f"run_dir={run_dir}",
        f"online.total_steps={cfg.total_steps}",
        f"eval.every={cfg.eval_every}",
        f"eval.episodes={cfg.eval_episodes}",
        "progress=false",
        *cfg.modip,
        *init,
        f"resume={str(resume).lower()}",
    ]


def read_results(cfg: GridConfig, method: str, seed: int) -> dict | None:
    """The run's results when it is finished (an evaluation at ``total_steps``): the copy kept
    in ``results_dir`` (it names its data), else the run directory's ``results.json``."""
    for path in (cfg.archived(method, seed), cfg.run_dir(method, seed) / "results.json"):
        if path is None or not path.is_file():
            continue
        results = json.loads(path.read_text())
        history = results.get("history") or []
        if history and history[-1]["env_steps"] >= cfg.total_steps:
            return results
    return None


def grid_fingerprint(cfg: GridConfig) -> str:
    """The fingerprint of the grid's dataset (read as its runs read it); ValueError when it is
    not the one ``dataset_fingerprint`` or a result kept in ``results_dir`` names."""
    found = dataset_fingerprint(load_task_dataset(cfg.task_config()))
    expected = {"dataset_fingerprint": cfg.dataset_fingerprint} if cfg.dataset_fingerprint else {}
    for path in sorted(Path(cfg.results_dir).glob("*.json")) if cfg.results_dir else ():
        expected[str(path)] = json.loads(path.read_text()).get("dataset_fingerprint")
    other = {name: fp for name, fp in expected.items() if fp != found}
    if other:
        raise ValueError(
            f"{cfg.dataset} has fingerprint {found}, but {other} name other data: results on "
            "other data are not these results. Remake the dataset with the commands of "
            "docs/results.md "
            "(the grid file names them) or give the grid another results_dir"
        )
    return found


def archive(cfg: GridConfig, method: str, seed: int, results: dict, fingerprint: str) -> None:
    """Keep a finished run's results in ``results_dir`` (once), stamped with its data's
    fingerprint (atomically: an interrupted copy leaves the previous one)."""
    path = cfg.archived(method, seed)
    if path is None or path.is_file():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    launched = cfg.run_dir(method, seed) / "init_from.json"
    init = json.loads(launched.read_text()) if launched.is_file() else results.get("init_from")
    write_json(path, {**results, "init_from": init, "dataset_fingerprint": fingerprint})
    print(f"compare: {method}-s{seed} kept in {path}")


def run_grid(cfg: GridConfig) -> list[str]:
    """Run every unfinished (method, seed) in turn; returns the ones that failed. ValueError
    before any run when the dataset is not the one the grid's results were made on."""
    fingerprint = grid_fingerprint(cfg)
    print(f"compare: {cfg.dataset}, fingerprint {fingerprint}")
    failed = []
    for method in cfg.methods:
        for seed in cfg.seeds:
            name = f"{method}-s{seed}"
            results = read_results(cfg, method, seed)
            if results is not None:
                print(f"compare: {name} finished, skipped")
                archive(cfg, method, seed, results, fingerprint)
                continue
            run_dir = cfg.run_dir(method, seed)
            try:
                cmd = command(cfg, method, seed)
            except ValueError as err:  # what it starts from is absent: never pretrain afresh
                print(f"compare: {name} cannot start: {err}", flush=True)
                failed.append(name)
                continue
            run_dir.mkdir(parents=True, exist_ok=True)
            if not (run_dir / "init_from.json").is_file():  # the first launch's start
                write_json(run_dir / "init_from.json", init_record(cfg, method, seed))
            print(f"compare: {name} running (output: {run_dir / 'grid.log'})", flush=True)
            with open(run_dir / "grid.log", "a") as log:
                code, stopped = _run_child(cmd, log)
            if stopped:
                print(f"compare: stopped by SIGTERM during {name}; rerun the command to resume")
                return [*failed, name]
            results = read_results(cfg, method, seed)
            if code or results is None:
                print(f"compare: {name} failed (exit {code}), see its grid.log")
                failed.append(name)
            else:
                archive(cfg, method, seed, results, fingerprint)
    return failed


def _run_child(cmd: list[str], log) -> tuple[int, bool]:
    """One run as a child process; returns its exit code and whether the grid was stopped.
    A SIGTERM to the grid is passed on to the run (which checkpoints on it) and stops the grid,
    so stopping the grid leaves no orphan run behind. The handler is in place before the child
    starts; a signal that comes while it starts is passed on once it has (exactly once: a
    second SIGTERM makes a run exit without its checkpoint)."""
    proc, received, forwarded = None, 0, 0

    def forward(signum, _frame):
        nonlocal received, forwarded
        received += 1
        if proc is not None:
            proc.send_signal(signum)
            forwarded += 1

    previous = signal.signal(signal.SIGTERM, forward)
    try:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        if received > forwarded:  # came while the child was starting
            forwarded += 1
            proc.send_signal(signal.SIGTERM)
        return proc.wait(), received > 0
    finally:
        signal.signal(signal.SIGTERM, previous)


def read_reread(cfg: GridConfig, method: str, seed: int, mode: str) -> dict | None:
    """One re-read with the grid's ``reread_episodes`` and ``reread_seed``, if made."""
    for path in cfg.reread_paths(method, seed, mode):
        if path.is_file():
            kept = json.loads(path.read_text())
            if kept["reread"] == cfg.reread_settings:
                return kept
    return None


def reread_grid(cfg: GridConfig) -> list[str]:
    """Evaluate each finished run's final checkpoint in its method's modes (``mode=reread``,
    module docstring) where not done yet; returns what could not be read (no checkpoint)."""
    from torchrl_modip.evaluate import run as evaluate

    fingerprint, missing = grid_fingerprint(cfg), []
    for method in cfg.methods:
        for seed in cfg.seeds:
            reread = METHODS[method].reread
            modes = [m for _, m in reread if read_reread(cfg, method, seed, m) is None]
            checkpoint = cfg.run_dir(method, seed) / CHECKPOINT
            if modes and (read_results(cfg, method, seed) is None or not checkpoint.is_file()):
                missing += [f"{method}-s{seed} {mode}" for mode in modes]
                continue
            for mode in modes:
                name = f"{method}-s{seed} {mode}"
                print(f"compare: re-reading {name} over {cfg.reread_episodes} episodes", flush=True)
                summary = evaluate(
                    str(checkpoint),
                    episodes=cfg.reread_episodes,
                    mode=mode,
                    seed=cfg.reread_seed,
                    num_envs=cfg.reread_num_envs,
                )
                kept = {**summary, "reread": cfg.reread_settings}
                kept["dataset_fingerprint"] = fingerprint
                for path in cfg.reread_paths(method, seed, mode):
                    path.parent.mkdir(parents=True, exist_ok=True)
                    write_json(path, kept)
    return missing


def _mean_std(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def collect_rows(cfg: GridConfig) -> tuple[dict, dict, list[str]]:
    """``(rows, curves, missing)`` over the finished runs: per label the final metric of each
    seed, the mean of its last ``last_evals`` online evaluations (one evaluation of 10 episodes
    swings widely: docs/history.md, "3.4 What one checkpoint's DP-alone number measures") and
    the wall time; per label
    ``{env_steps: [metric per seed]}``; ``missing`` names unfinished runs."""
    finals: dict[str, list[float]] = {}
    lasts: dict[str, list[float]] = {}
    curves: dict[str, dict[int, list[float]]] = {}
    wall: dict[str, list[float]] = {}
    missing, fingerprints = [], set()
    for method in cfg.methods:
        for seed in cfg.seeds:
            results = read_results(cfg, method, seed)
            if results is None:
                missing.append(f"{method}-s{seed}")
                continue
            fingerprints.add(results.get("dataset_fingerprint", "not recorded"))
            if method == "modip":
                finals.setdefault(BC_LABEL, []).append(results["bc"]["metric"])
            for label, key in METHODS[method].curves:
                if key not in results["history"][-1]:  # a run with eval.modes leaving it out
                    continue
                finals.setdefault(label, []).append(results["history"][-1][key])
                online = [e[key] for e in results["history"] if e["env_steps"] > 0 and key in e]
                lasts.setdefault(label, []).append(float(np.mean(online[-cfg.last_evals :])))
                wall.setdefault(label, []).append(results["wall_time_s"])
                points = curves.setdefault(label, {})
                for entry in results["history"]:
                    if key in entry:
                        points.setdefault(entry["env_steps"], []).append(entry[key])
    rows = {"finals": finals, "last_evals": lasts, "wall_time_s": wall}
    rows.update(rereads=collect_rereads(cfg), dataset_fingerprints=sorted(fingerprints))
    return rows, curves, missing


def collect_rereads(cfg: GridConfig) -> dict[str, dict[int, float]]:
    """Per label, the re-read metric of each seed that has one (``mode=reread``)."""
    rereads: dict[str, dict[int, float]] = {}
    for method in cfg.methods:
        for seed in cfg.seeds:
            for label, mode in METHODS[method].reread:
                kept = read_reread(cfg, method, seed, mode)
                if kept is not None:
                    rereads.setdefault(label, {})[seed] = kept["metric"]
    return rereads


def reread_table(cfg: GridConfig, rereads: dict[str, dict[int, float]], metric: str) -> list[str]:
    """The re-reads as markdown: per seed, mean ± std, and the paired difference to the BC of
    the same seed (mean ± standard error over the seeds both have)."""
    seeds = list(cfg.seeds)
    lines = [
        f"Final checkpoints re-read over {cfg.reread_episodes} episodes (reset seeds "
        f"{cfg.reread_seed} + i, the same for every run), {metric}:",
        "",
        f"| method | {' | '.join(f'seed {s}' for s in seeds)} | mean ± std | "
        "paired difference to BC (mean ± se) |",
        "|---|" + "---|" * (len(seeds) + 2),
    ]
    bc = rereads.get(BC_LABEL, {})
    for label, values in rereads.items():
        cells = [f"{values[s]:.3f}" if s in values else "—" for s in seeds]
        mean = "{:.3f} ± {:.3f}".format(*_mean_std(list(values.values())))
        diffs = [values[s] - bc[s] for s in seeds if s in values and s in bc]
        paired = "—"
        if label != BC_LABEL and len(diffs) > 1:
            paired = f"{np.mean(diffs):+.3f} ± {np.std(diffs, ddof=1) / np.sqrt(len(diffs)):.3f}"
        lines.append(f"| {label} | {' | '.join(cells)} | {mean} | {paired} |")
    return lines


def write_table(cfg: GridConfig, rows: dict, missing: list[str], metric: str) -> Path:
    """``table.md``: mean ± sample std over seeds of each method's final metric and of its
    per-seed mean over the last ``last_evals`` evaluations."""
    data = f" (fingerprint {', '.join(rows['dataset_fingerprints'])})" if rows["finals"] else ""
    lines = [
        f"{cfg.task} on `{cfg.dataset}`{data}, "
        f"{cfg.total_steps} online env steps, {cfg.eval_episodes} evaluation episodes per seed",
        "",
        f"| method | final {metric} (mean ± std) | mean of the last {cfg.last_evals} "
        "evaluations (mean ± std) | seeds | wall time per run (min) |",
        "|---|---|---|---|---|",
    ]

    def cell(values: list[float] | None) -> str:
        return "—" if not values else "{:.3f} ± {:.3f}".format(*_mean_std(values))

    for label, values in rows["finals"].items():
        wall = rows["wall_time_s"].get(label)
        wall_text = f"{np.mean(wall) / 60:.1f}" if wall else "—"
        last = cell(rows["last_evals"].get(label))
        lines.append(f"| {label} | {cell(values)} | {last} | {len(values)} | {wall_text} |")
    if missing:
        lines += ["", f"Not finished (left out): {', '.join(missing)}"]
    if rows["rereads"]:
        lines += ["", *reread_table(cfg, rows["rereads"], metric)]
    path = Path(cfg.grid_dir) / "table.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def plot_grid(cfg: GridConfig, rows: dict, curves: dict, metric: str) -> Path:
    """``<task>.png``: each method's mean over seeds vs env steps with a ± std band (at the
    evaluation points every finished seed has), BC's mean as a horizontal line; beside it,
    when there are re-reads, each label's re-read per seed (dots) and mean ± std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rereads = rows["rereads"]
    if rereads:
        fig, (ax, side) = plt.subplots(
            1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [3, 2]}
        )
        plot_rereads(cfg, side, rereads, metric)
    else:
        fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, points in curves.items():
        seeds = len(rows["finals"][label])
        steps = sorted(s for s, values in points.items() if len(values) == seeds)
        stats = np.array([_mean_std(points[s]) for s in steps])
        (line,) = ax.plot(steps, stats[:, 0], marker="o", label=label)
        ax.fill_between(
            steps,
            stats[:, 0] - stats[:, 1],
            stats[:, 0] + stats[:, 1],
            alpha=0.2,
            color=line.get_color(),
        )
    if BC_LABEL in rows["finals"]:
        bc = float(np.mean(rows["finals"][BC_LABEL]))
        ax.axhline(bc, color="gray", linestyle="--", label=BC_LABEL)
    ax.set_title(f"{cfg.task} ({cfg.dataset})")
    ax.set_xlabel("online env steps")
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(cfg.grid_dir) / f"{cfg.task}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_rereads(cfg: GridConfig, ax, rereads: dict[str, dict[int, float]], metric: str) -> None:
    """The final checkpoints' re-reads: one row per label, its seeds as dots, mean ± std."""
    labels = list(rereads)
    for row, label in enumerate(labels):
        values = list(rereads[label].values())
        mean, std = _mean_std(values)
        ax.errorbar(mean, row, xerr=std, fmt="D", color="black", capsize=4)
        ax.scatter(values, [row] * len(values), alpha=0.6, zorder=3)
    if BC_LABEL in rereads:
        bc = float(np.mean(list(rereads[BC_LABEL].values())))
        ax.axvline(bc, color="gray", linestyle="--")
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(f"{metric}, final checkpoint over {cfg.reread_episodes} episodes")
    ax.set_title("re-read: seeds (dots), mean ± std")
    ax.grid(alpha=0.3, axis="x")


def report(cfg: GridConfig) -> list[str]:
    """Table, figure and ``summary.json`` from the finished runs; returns the missing ones."""
    rows, curves, missing = collect_rows(cfg)
    Path(cfg.grid_dir).mkdir(parents=True, exist_ok=True)
    metric = "success_rate" if default_task(cfg.task).sparse else "return"
    table = write_table(cfg, rows, missing, metric)
    summary = {"grid": {k: getattr(cfg, k) for k in (f.name for f in fields(cfg))}, **rows}
    (Path(cfg.grid_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
    if curves:
        print(f"compare: figure {plot_grid(cfg, rows, curves, metric)}")
    print(table.read_text(), end="")
    print(f"compare: table {table}")
    return missing


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(arg in ("-h", "--help", "help") for arg in argv):
        print(__doc__)
        return 0
    try:
        cfg = parse_grid(argv)
    except (ValueError, TypeError, OSError, yaml.YAMLError) as err:
        print(f"compare: error: {err}", file=sys.stderr)
        return 2
    os.makedirs(cfg.grid_dir, exist_ok=True)
    try:
        if cfg.mode == "run":
            failed = run_grid(cfg)
        elif cfg.mode == "reread":
            failed = reread_grid(cfg)
        else:
            failed = []
    except ValueError as err:  # the data: missing, unreadable (DatasetError) or not the grid's
        print(f"compare: error: {err}", file=sys.stderr)
        return 2
    missing = report(cfg)
    return 1 if failed or missing else 0


if __name__ == "__main__":
    sys.exit(main())
