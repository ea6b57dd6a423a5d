"""RLPD (``torchrl_modip.baselines.rlpd``: symmetric batches, LayerNorm ensemble with subset-min
targets, end to end with resume) and the comparison grid (``benchmarks/compare.py``) at smoke
size, on a hopper dataset recorded in the test."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib.pyplot as plt
import pytest
import torch
import yaml
from tensordict import TensorDict
from torch import nn

from torchrl_modip.baselines import dsrl, make_replay_buffer, parl, rlpd
from torchrl_modip.baselines.online import parse_baseline_args
from torchrl_modip.baselines.pretrained import load_pretrained_dp
from torchrl_modip.data import dataset_fingerprint, load_minari
from torchrl_modip.evaluate import run as evaluate
from torchrl_modip.runtime import RunStopped
from torchrl_modip.train import compose
from torchrl_modip.training.config import TrainConfig

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import compare  # noqa: E402
from conftest import HOPPER_DATASET  # noqa: E402
from test_training import TINY  # noqa: E402

DATASET = HOPPER_DATASET  # recorded by conftest.minari_root
# RLPD shrunk to seconds: tiny nets and batches, UTD 1, 20-step episodes.
RLPD_TINY = [
    "hidden=[16,16]",
    "batch_size=8",
    "utd=1",
    "warmup=50",
    "num_qvalue_nets=3",
    "eval_episodes=1",
    "max_episode_steps=20",
    "progress=false",
]
PARL_TINY = ["hidden=[16,16]", "batch_size=8", "distill_batch=8", "utd=1", "warmup=20"]
PARL_TINY += ["num_samples=4", "top_k=2", "target_samples=2"]
# test_training.TINY's MODIP sizes; budget, evaluation and episode length are the grid's.
GRID_KEYS = ("online.total_steps", "eval.every", "eval.episodes", "task.max_episode_steps")
MODIP_TINY = ["preset=smoke"] + [o for o in TINY if not o.startswith(GRID_KEYS + ("progress",))]


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _transitions(n: int, value: float, obs_dim: int = 3, reward: float = 0.0) -> TensorDict:
    obs = torch.full((n, obs_dim), value)
    flag = torch.zeros(n, 1, dtype=torch.bool)
    next_ = {"observation": obs, "reward": torch.full((n, 1), reward)}
    next_.update(terminated=flag, truncated=flag, done=flag)
    return TensorDict(observation=obs, action=torch.zeros(n, 1), next=next_, batch_size=[n])


def test_symmetric_batches_are_half_offline_half_online():
    utd, batch = 3, 10
    offline = rlpd.make_offline_buffer(_transitions(50, 0.0), utd * batch // 2)
    online = make_replay_buffer(50, utd * batch // 2)
    online.extend(_transitions(7, 1.0))
    batches = rlpd.sample_symmetric(offline, online, utd, batch)
    assert batches.shape == (utd, batch)
    is_online = batches["observation"][..., 0]
    assert is_online.sum(-1).tolist() == [batch / 2] * utd


def test_ensemble_size_layer_norm_and_subset_min_target():
    """RLPD's defaults: 10 LayerNorm critics, the target's min over a random 2 of them."""
    torch.manual_seed(0)
    config = rlpd.RLPDConfig(hidden=(8, 8), backup_entropy=False)
    agent = rlpd.RLPDAgent(3, 1, config, sparse=False)
    loss = agent.loss
    assert loss.qvalue_network_params.batch_size == torch.Size([10])
    norms = [m for m in loss.qvalue_network.modules() if isinstance(m, nn.LayerNorm)]
    assert len(norms) == 2 and not any(isinstance(m, nn.LayerNorm) for m in agent.actor.modules())
    assert loss.target_entropy == -0.5  # RLPD: -action_dim / 2
    # Target net i outputs the constant i: a min over all nets would always give 0.
    target = loss.target_qvalue_network_params
    for key, value in target.items(True, True):
        value.data.zero_()
        if key[-1] == "bias" and value.shape[-1] == 1:
            value.data.copy_(torch.arange(10.0).reshape(10, 1))
    batch = _transitions(4, 0.5)
    draws = [loss._compute_target_v2(batch)[0].item() / config.gamma for _ in range(300)]
    assert set(round(d) for d in draws) <= set(range(9)) and len(set(draws)) > 2
    # min of 2 of 10 without replacement: P(min = k) = (9 - k) / 45, E = 8 / 3 (sd 2.2)
    assert abs(sum(draws) / len(draws) - 8 / 3) < 0.4
    out = agent.update(rlpd.sample_symmetric(*[_buffer(v) for v in (0.0, 1.0)], 2, 8))
    assert set(out.keys()) == {"loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"}


def _critic_linears(agent) -> int:
    return sum(isinstance(m, nn.Linear) for m in agent.loss.qvalue_network.modules())


def test_rlpd_recipe_on_sparse_tasks_and_the_earlier_settings_by_flags():
    config = rlpd.RLPDConfig()
    assert (config.utd, config.warmup, config.layer_norm) == (10, 1000, True)
    torch.manual_seed(0)
    small = rlpd.RLPDConfig(hidden=(8, 8), batch_size=8)
    sparse = rlpd.RLPDAgent(3, 1, small, sparse=True)
    dense = rlpd.RLPDAgent(3, 1, small, sparse=False)
    assert _critic_linears(sparse) == 4 and _critic_linears(dense) == 3  # 3 hidden layers
    assert not sparse.loss.backup_entropy and dense.loss.backup_entropy
    successes = [_buffer(v, reward=1.0) for v in (0.0, 1.0)]  # every step a success
    seen = {}
    for name, agent in (("sparse", sparse), ("dense", dense)):
        agent.update = lambda batches, name=name: seen.setdefault(name, batches)
        agent.learn(*successes)
    assert seen["sparse"].shape == (10, 8)  # utd minibatches, half offline, half online
    assert (seen["sparse"]["next", "reward"] == 0).all()  # r - 1: -1/0 rewards
    assert (seen["dense"]["next", "reward"] == 1).all()
    args = ["task=lift", "run_dir=x", "utd=5", "warmup=5000", "reward_offset=0"]
    args += ["critic_hidden=[8,8]", "hidden=[8,8]"]
    old = parse_baseline_args(args, rlpd.CONFIG_ARGS, rlpd.RLPDConfig.from_dict)["config"]
    assert (old.utd, old.warmup) == (5, 5000)
    old_agent = rlpd.RLPDAgent(3, 1, old, sparse=True)
    assert old_agent.reward_offset == 0 and _critic_linears(old_agent) == 3


def _buffer(value: float, reward: float = 0.0):
    buffer = make_replay_buffer(20, 8)
    buffer.extend(_transitions(20, value, reward=reward))
    return buffer


def _log_steps(run_dir: Path) -> list[int]:
    with open(run_dir / "log.csv", newline="") as f:
        return [int(row["env_steps"]) for row in csv.DictReader(f)]


def test_rlpd_runs_writes_results_and_resumes(minari_root, tmp_path):
    run_dir = tmp_path / "rlpd"
    args = ["task=hopper", f"dataset={DATASET}", f"dataset_root={minari_root}", *RLPD_TINY]
    args += [f"run_dir={run_dir}", "eval_every=100", "seed=3"]
    assert rlpd.main(args + ["total_steps=200"]) == 0
    results = json.loads((run_dir / "results.json").read_text())
    assert (results["method"], results["task"], results["seed"]) == ("rlpd", "hopper", 3)
    assert (
        results["metric"] == "return"
        and results["final"]["metric"] == results["final"]["return_mean"]
    )
    assert [h["env_steps"] for h in results["history"]] == [0, 100, 200]
    assert results["updates"] == 200 - 50  # UTD 1 after the warm-up
    assert rlpd.main(args + ["total_steps=200"]) == 2  # an existing run needs resume=true
    # Rows a killed process wrote after its last checkpoint are dropped on resume.
    with open(run_dir / "log.csv", "a") as f:
        f.write("250,0,0,0,0,0,0,0,,,,,,\n")
    assert rlpd.main(args + ["total_steps=300", "resume=true"]) == 0
    results = json.loads((run_dir / "results.json").read_text())
    assert [h["env_steps"] for h in results["history"]] == [0, 100, 200, 300]
    assert results["updates"] == 300 - 50 and results["env_steps"] == 300
    assert _log_steps(run_dir) == [0, 100, 200, 300]
    assert rlpd.main(args + ["total_steps=300", "resume=true"]) == 0  # nothing left to do


def test_rlpd_stops_on_sigterm_with_a_checkpoint_and_resumes(minari_root, tmp_path, monkeypatch):
    """SIGTERM mid-interval: ``last.pt`` is written at the batch boundary (no evaluation lost or
    repeated) and ``resume=true`` reaches the same end as an uninterrupted run."""
    run_dir = tmp_path / "rlpd"
    args = ["task=hopper", f"dataset={DATASET}", f"dataset_root={minari_root}", *RLPD_TINY]
    args += [f"run_dir={run_dir}", "eval_every=100", "seed=3"]
    update, calls = rlpd.RLPDAgent.update, []

    def update_then_signal(self, batches):
        calls.append(1)
        if len(calls) == 25:  # env step 75, between evaluations
            signal.raise_signal(signal.SIGTERM)
        return update(self, batches)

    monkeypatch.setattr(rlpd.RLPDAgent, "update", update_then_signal)
    with pytest.raises(RunStopped) as info:
        rlpd.main(args + ["total_steps=200"])
    assert info.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers are restored
    state = torch.load(run_dir / "last.pt", weights_only=False)
    assert state["counters"]["env_steps"] == 80  # the end of the batch it arrived in
    assert state["counters"]["updates"] == 30 and len(state["replay"]) == 80
    assert _log_steps(run_dir) == [0]
    monkeypatch.undo()
    assert rlpd.main(args + ["total_steps=200", "resume=true"]) == 0
    results = json.loads((run_dir / "results.json").read_text())
    assert [h["env_steps"] for h in results["history"]] == [0, 100, 200]
    assert results["updates"] == 200 - 50 and _log_steps(run_dir) == [0, 100, 200]


def test_smoke_grid_writes_table_and_figure(minari_root, tmp_path, capsys):
    grid = {
        "task": "hopper",
        "dataset": DATASET,
        "dataset_root": str(minari_root),
        "seeds": [0],
        "total_steps": 40,
        "eval_every": 20,
        "eval_episodes": 1,
        "max_episode_steps": 20,
        "modip": MODIP_TINY,
        "rlpd": ["hidden=[16,16]", "batch_size=8", "utd=1", "warmup=20", "num_qvalue_nets=3"],
        "dsrl": ["hidden=[16,16]", "batch_size=8", "utd=1", "warmup=20"],
        "parl": PARL_TINY,
        "grid_dir": str(tmp_path / "grid"),
        "results_dir": str(tmp_path / "kept"),
    }
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(grid))
    assert compare.main([f"grid={path}"]) == 0
    table = (tmp_path / "grid" / "table.md").read_text()
    fingerprint = dataset_fingerprint(load_minari(DATASET, root=minari_root))
    assert f"(fingerprint {fingerprint})" in table.splitlines()[0]
    labels = [line.split("|")[1].strip() for line in table.splitlines() if line.startswith("| ")]
    expected = [compare.BC_LABEL, "MODIP (planner)", "MODIP (policy only)"]
    expected += ["BC continued (policy only)", "MODIP, no distillation (planner)"]
    assert labels[1:] == expected + ["MLP prior (planner)", "RLPD", "DSRL", "PA-RL"]
    # Two online evaluations (20, 40): the second read-out is their mean, the first the last.
    curves = json.loads((tmp_path / "grid" / "modip-s0" / "results.json").read_text())["history"]
    row = next(line for line in table.splitlines() if line.startswith("| MODIP (planner)"))
    final, last = row.split("|")[2:4]
    assert float(final.split("±")[0]) == pytest.approx(curves[-1]["planner"], abs=1e-3)
    mean = (curves[-1]["planner"] + curves[-2]["planner"]) / 2
    assert float(last.split("±")[0]) == pytest.approx(mean, abs=1e-3)
    # The control and the MLP prior started from MODIP's model stage (the control: the same BC).
    control = tmp_path / "grid" / "bc_continued-s0"
    shared = tmp_path / "grid" / "modip-s0" / "checkpoints" / "pretrained_model.pt"
    for run in (control, tmp_path / "grid" / "prior_mlp-s0"):
        assert yaml.safe_load((run / "config.yaml").read_text())["init_from"] == str(shared)
    history = json.loads((control / "results.json").read_text())["history"]
    assert history[0]["policy"] == curves[0]["policy"]
    figure = tmp_path / "grid" / "hopper.png"
    width = plt.imread(figure).shape[1]  # the curves alone: no re-reads yet
    summary = json.loads((tmp_path / "grid" / "summary.json").read_text())
    assert all(len(v) == 1 for v in summary["finals"].values())
    # A rerun skips every finished run; report mode only redraws.
    runs = sorted(p.name for p in (tmp_path / "grid").iterdir() if p.is_dir())
    assert runs == ["bc_continued-s0", "dsrl-s0", "modip-s0", "parl-s0", "prior_mlp-s0", "rlpd-s0"]
    # The peers started from MODIP's BC: their kept results name it (path and fingerprint).
    bc_source = tmp_path / "grid" / "modip-s0" / "checkpoints" / "last.pt"
    bc = load_pretrained_dp(bc_source)
    for peer in ("dsrl", "parl"):
        kept = json.loads((tmp_path / "kept" / f"{peer}-s0.json").read_text())
        assert kept["method"] == peer and kept["init_from"] == bc.init_from()
        assert kept["init_from"]["path"] == str(bc_source)
    inits = {r: json.loads((tmp_path / "kept" / f"{r}.json").read_text()) for r in runs}
    inits = {r: kept["init_from"] for r, kept in inits.items()}
    assert inits["modip-s0"] == inits["rlpd-s0"] == "none"
    assert inits["bc_continued-s0"] == inits["prior_mlp-s0"]
    assert inits["prior_mlp-s0"]["path"] == str(shared)
    # A peer's run resumes on the DP it began with, one evaluation further.
    for peer, entry in (("dsrl", dsrl), ("parl", parl)):
        resumed = tmp_path / f"{peer}-resumed"
        shutil.copytree(tmp_path / "grid" / f"{peer}-s0", resumed)
        args = compare.command(compare.parse_grid([f"grid={path}"]), peer, 0)[3:]
        args = [a for a in args if not a.startswith(("run_dir=", "total_steps="))]
        assert entry.main([*args, f"run_dir={resumed}", "total_steps=60"]) == 0
        history = json.loads((resumed / "results.json").read_text())["history"]
        assert [h["env_steps"] for h in history] == [0, 20, 40, 60]
    mtimes = {r: (tmp_path / "grid" / r / "results.json").stat().st_mtime for r in runs}
    assert compare.main([f"grid={path}"]) == 0
    assert compare.main([f"grid={path}", "mode=report", "seeds=[0,1]"]) == 1  # s1 missing
    assert "Not finished (left out): modip-s1" in (tmp_path / "grid" / "table.md").read_text()
    assert mtimes == {r: (tmp_path / "grid" / r / "results.json").stat().st_mtime for r in runs}

    # mode=reread: each final checkpoint again, on other reset seeds, in each of its modes.
    assert compare.main([f"grid={path}", "mode=reread", "reread_episodes=2", "reread_seed=7"]) == 0
    checkpoint = tmp_path / "grid" / "modip-s0" / "checkpoints" / "last.pt"
    direct = evaluate(str(checkpoint), episodes=2, mode="bc", seed=7)
    kept_bc = tmp_path / "kept" / "reread" / "modip-s0-bc.json"
    assert json.loads(kept_bc.read_text())["returns"] == direct["returns"]
    assert json.loads(kept_bc.read_text())["dataset_fingerprint"] == fingerprint
    table = (tmp_path / "grid" / "table.md").read_text()
    reread = table.split("re-read over 2 episodes")[1].splitlines()
    rows = {line.split("|")[1].strip(): line.split("|")[2:] for line in reread if line[:2] == "| "}
    assert list(rows)[1:] == [
        *expected,
        "MLP prior: its Gaussian BC",
        "MLP prior: actor alone",
        "MLP prior (planner)",
    ]  # RLPD's checkpoint is not a MODIP agent: not re-read
    assert float(rows[compare.BC_LABEL][0]) == pytest.approx(direct["metric"], abs=1e-3)
    assert plt.imread(figure).shape[1] > width  # the re-reads' panel beside the curves
    made = kept_bc.stat().st_mtime
    assert compare.main([f"grid={path}", "mode=reread", "reread_episodes=2", "reread_seed=7"]) == 0
    assert kept_bc.stat().st_mtime == made  # read once
    assert compare.main([f"grid={path}", "mode=report"]) == 0
    table = (tmp_path / "grid" / "table.md").read_text()
    assert "re-read" not in table  # made with other reread settings than the default ones

    # Another machine: the run directories are gone, the kept results (stamped) finish the grid.
    kept = {r: json.loads((tmp_path / "kept" / f"{r}.json").read_text()) for r in runs}
    assert {k["dataset_fingerprint"] for k in kept.values()} == {fingerprint}
    assert kept["modip-s0"]["history"] == curves
    shutil.rmtree(tmp_path / "grid")
    assert compare.main([f"grid={path}"]) == 0
    assert sorted(p.name for p in (tmp_path / "grid").iterdir() if p.is_dir()) == []
    assert (tmp_path / "grid" / "table.md").read_text() == table
    assert compare.main([f"grid={path}", "mode=reread", "reread_episodes=2", "reread_seed=7"]) == 0
    assert kept_bc.stat().st_mtime == made  # the kept re-reads, with no checkpoint left
    assert "re-read over 2 episodes" in (tmp_path / "grid" / "table.md").read_text()
    # Other data than the kept results were made on: refused before any run, by name.
    assert compare.main([f"grid={path}", "dataset_fingerprint=0123456789abcdef"]) == 2
    assert "0123456789abcdef" in capsys.readouterr().err
    stamped = tmp_path / "kept" / "rlpd-s0.json"
    stamped.write_text(json.dumps({**kept["rlpd-s0"], "dataset_fingerprint": "other"}))
    assert compare.main([f"grid={path}"]) == 2
    err = capsys.readouterr().err
    assert str(stamped) in err and fingerprint in err and len(err.strip().splitlines()) == 1


def _processes_naming(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and text in (entry / "cmdline").read_text():
                pids.append(int(entry.name))
        except OSError:
            pass  # gone meanwhile
    return pids


def test_sigterm_to_the_grid_stops_its_run_with_a_checkpoint(minari_root, tmp_path):
    """Stopping ``compare.py`` with SIGTERM passes the signal on to the run it waits for (which
    checkpoints) instead of leaving that run behind, and starts no further run."""
    rlpd_args = ["hidden=[16,16]", "batch_size=8", "utd=1", "warmup=20", "num_qvalue_nets=3"]
    grid = {"task": "hopper", "dataset": DATASET, "dataset_root": str(minari_root)}
    grid.update(seeds=[0, 1], methods=["rlpd"], total_steps=100_000, eval_every=100_000)
    grid.update(eval_episodes=1, max_episode_steps=20, rlpd=rlpd_args)
    grid["grid_dir"] = str(tmp_path / "grid")
    path = tmp_path / "grid.yaml"
    path.write_text(yaml.safe_dump(grid))
    run_dir = tmp_path / "grid" / "rlpd-s0"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "benchmarks" / "compare.py"), f"grid={path}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        # step 0 logged: the run is in its loop (the header is written before it)
        while not ((run_dir / "log.csv").is_file() and _log_steps(run_dir)):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        assert _processes_naming(f"run_dir={run_dir}")
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
        orphans = _processes_naming(f"run_dir={run_dir}")
        for pid in orphans:  # what the grid left behind: the failure, not a stray process
            os.kill(pid, signal.SIGKILL)
    assert proc.returncode == 1 and "stopped by SIGTERM during rlpd-s0" in out
    assert not orphans
    assert (run_dir / "last.pt").is_file() and not (tmp_path / "grid" / "rlpd-s1").exists()


_STARTING_SIGTERM = """
import signal, subprocess, sys
sys.path.insert(0, sys.argv[1])
import compare

class Popen(subprocess.Popen):  # SIGTERM to the grid while its run is starting
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        signal.raise_signal(signal.SIGTERM)

compare.subprocess.Popen = Popen
child = [sys.executable, "-c", "import time; time.sleep(60)"]
print(compare._run_child(child, None))
"""


def test_sigterm_while_the_run_starts_is_passed_on():
    """A SIGTERM that comes while the grid starts a run is not lost (nor kills the grid): it
    reaches the run once the run exists, and the grid reports itself stopped."""
    out = subprocess.run(
        [sys.executable, "-c", _STARTING_SIGTERM, str(ROOT / "benchmarks")],
        capture_output=True,
        text=True,
        timeout=50,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"({-signal.SIGTERM}, True)"


def test_a_run_from_modip_refuses_to_start_without_it(minari_root, tmp_path, capsys):
    """bc_continued, prior_mlp, DSRL and PA-RL start from the modip run of their seed; without
    it they are not launched (no silent fresh pretraining): each fails naming the file."""
    grid = compare.GridConfig(
        task="hopper",
        dataset=DATASET,
        dataset_root=str(minari_root),
        seeds=(0,),
        methods=("bc_continued", "prior_mlp", "dsrl", "parl"),
        total_steps=20,
        eval_every=20,
        grid_dir=str(tmp_path / "grid"),
    )
    assert compare.run_grid(grid) == [f"{m}-s0" for m in grid.methods]
    out = capsys.readouterr().out
    missing = tmp_path / "grid" / "modip-s0" / "checkpoints"
    assert f"{missing / 'pretrained_model.pt'}, which does not exist" in out
    assert f"dsrl-s0 cannot start: dsrl-s0 starts from {missing / 'last.pt'}" in out
    assert not any((tmp_path / "grid" / f"{m}-s0").exists() for m in grid.methods)


def test_report_leaves_out_modes_a_run_did_not_evaluate(tmp_path):
    """A run made with ``eval.modes=[policy]`` has no planner entries: the report gives its
    policy and BC rows and no planner row, instead of failing on the missing key."""
    cfg = compare.GridConfig(seeds=(1,), methods=("modip",), total_steps=10, grid_dir=str(tmp_path))
    history = [{"env_steps": 0, "policy": 5.0}, {"env_steps": 10, "policy": 7.0}]
    results = {"bc": {"metric": 5.0}, "history": history, "wall_time_s": 60.0}
    cfg.run_dir("modip", 1).mkdir(parents=True)
    (cfg.run_dir("modip", 1) / "results.json").write_text(json.dumps(results))
    rows, curves, missing = compare.collect_rows(cfg)
    assert rows["finals"] == {compare.BC_LABEL: [5.0], "MODIP (policy only)": [7.0]}
    assert "MODIP (planner)" not in curves and not missing


def test_grid_rejects_unknown_keys_and_methods(capsys):
    assert compare.main(["nope=1"]) == 2
    assert compare.main(["methods=[modip,sac]"]) == 2
    assert compare.main(["mode=reread", "reread_episodes=0"]) == 2
    assert compare.main(["mode=rerun"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and "nope" in err[0] and "sac" in err[1]
    assert "reread_episodes" in err[2] and "rerun" in err[3]


@pytest.mark.parametrize("path", sorted((ROOT / "benchmarks" / "grids").glob("*.yaml")))
def test_shipped_grids_compose(path, tmp_path):
    """Each shipped grid file parses, and the MODIP run it launches is a valid config
    with the budget, evaluation and recipe the file names (run directories under tmp_path: a
    grid run in the checkout, with its checkpoints, would change the commands)."""
    grid = compare.parse_grid([f"grid={path}", f"grid_dir={tmp_path}"])
    stage = grid.run_dir("modip", 1) / compare.PRETRAINED_CHECKPOINT
    stage.parent.mkdir(parents=True)
    stage.touch()  # the commands only name MODIP's model stage, which the variants start from
    argv = compare.command(grid, "prior_mlp", 1)[2:]
    cfg = TrainConfig.from_dict(compose([a for a in argv if not a.startswith("resume=")]))
    assert (cfg.task.name, cfg.task.dataset, cfg.seed) == (grid.task, grid.dataset, 1)
    assert cfg.online.total_steps == grid.total_steps and cfg.eval.every == grid.eval_every
    assert cfg.ablation == "prior_mlp" and cfg.recipe == "competent"
    assert cfg.schedule.beta_steps == round(grid.total_steps * cfg.online.updates_per_step)
    argv = compare.command(grid, "bc_continued", 1)[2:]
    control = TrainConfig.from_dict(compose([a for a in argv if not a.startswith("resume=")]))
    assert control.online.policy_target == "offline"
    # The control differs from MODIP's own run in what the DP learns from online, nothing else.
    argv = compare.command(grid, "modip", 1)[2:]
    modip = TrainConfig.from_dict(compose([a for a in argv if not a.startswith("resume=")]))
    differ = {k for k, v in control.to_dict().items() if modip.to_dict()[k] != v}
    assert differ == {"ablation", "online", "run_dir", "init_from"}  # from MODIP's model stage
    assert control.replace(**{"online.policy_target": "planner"}).online == modip.online
    # TD-MPC2 pretrains on its own: its model stage trains on policy-coupled targets.
    argv = compare.command(grid, "tdmpc2", 1)[2:]
    tdmpc2 = TrainConfig.from_dict(compose([a for a in argv if not a.startswith("resume=")]))
    assert tdmpc2.online.policy_target == "tdmpc2" and tdmpc2.init_from is None
    assert tdmpc2.offline == modip.offline and tdmpc2.model == modip.model


def test_tdmpc2_runs_only_where_named():
    """The grids whose results are kept ran without TD-MPC2: it is not a default method."""
    assert "tdmpc2" not in compare.GridConfig().methods
    assert compare.parse_grid(["methods=[modip,tdmpc2]"]).methods == ("modip", "tdmpc2")
