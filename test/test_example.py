"""Entry points: ``python -m torchrl_modip.train`` as ``examples/modip_d4rl.py`` runs it (bad
overrides, missing dataset, resume after SIGKILL), ``python -m torchrl_modip.evaluate`` and the
custom-loop example."""

from __future__ import annotations

import json
import math
import os
import runpy
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import HOPPER_DATASET, TINY_SIZES

from torchrl_modip import diagnose, diagnose_planner, train
from torchrl_modip import evaluate as evaluate_cli

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "examples" / "modip_d4rl.py"

TINY = ["preset=smoke", *TINY_SIZES]
ENV = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")


def data_args(root: Path) -> list[str]:
    return [f"task.dataset_root={root}", f"task.dataset={HOPPER_DATASET}"]


@pytest.mark.parametrize(
    "args, expected",
    [
        (["task=nope"], "Could not find 'task/nope' (available: can, halfcheetah"),
        (["planner.num_samples=abc"], "planner.num_samples: expected an integer"),
    ],
)
@pytest.mark.integration
def test_bad_override_one_line_subprocess(args, expected):
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=ENV, timeout=120
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0]


@pytest.mark.parametrize(
    "args, expected",
    [
        (["foo=1"], "Could not override 'foo'"),
        (["preset=huge"], "Could not find 'preset/huge'"),
        (["ablation=nope"], "Could not find 'ablation/nope'"),
        (["task.name=nope"], "task.name: unknown task 'nope'"),
        (
            ["planner.terminal=x"],
            "planner.terminal: must be one of value, behaviour_value, q, none",
        ),
        (["optim.lr=-1"], "optim.lr: must be > 0"),
        (["online.frames_per_batch=7"], "online.total_steps: must be a multiple"),
        (["=x"], "Could not override"),
    ],
)
def test_bad_override_one_line(args, expected, capsys):
    assert train.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0]


def test_planner_settings_read_like_hydra_on_the_evaluate_command_line():
    # PyYAML alone reads 1e-6 as a string; Hydra (the training command line) reads a float.
    kwargs = evaluate_cli.parse_args(
        ["checkpoint=x.pt", "planner.temperature=1e-6", "planner.terminal=none"]
    )
    assert kwargs["planner"] == {"planner.temperature": 1e-6, "planner.terminal": "none"}
    assert train.compose(["planner.temperature=1e-6"])["planner"]["temperature"] == 1e-6


def test_missing_dataset_is_recorded_then_trained(tmp_path, capsys):
    args = [
        f"task.dataset_root={tmp_path / 'empty_root'}",
        "task.download=false",
        "task.collect_episodes=3",
        f"runs_root={tmp_path / 'runs'}",
        "online.total_steps=20",
        "online.frames_per_batch=20",
        "eval.every=20",
        *TINY,
    ]
    assert train.main(args) == 0
    out = capsys.readouterr().out
    notice = [line for line in out.splitlines() if "not available" in line]
    assert len(notice) == 1 and "local/hopper/random3-v0" in notice[0]
    assert (tmp_path / "empty_root" / "local" / "hopper" / "random3-v0").is_dir()
    # A second run reuses the recorded dataset instead of recording again.
    assert train.main(args) == 0
    assert "using local dataset local/hopper/random3-v0" in capsys.readouterr().out


def _csv_steps(run_dir: Path, name: str) -> list[int]:
    path = next((run_dir / "logs").glob(f"*/scalars/{name}.csv"))
    return [int(line.split(",")[0]) for line in path.read_text().splitlines()]


@pytest.mark.integration
@pytest.mark.parametrize("collector", ["sync", "async"])
def test_resume_after_sigkill(minari_root, tmp_path, collector):
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        str(SCRIPT),
        *TINY,
        *data_args(minari_root),
        f"run_dir={run_dir}",
        f"online.collector={collector}",
        "online.total_steps=300",
        "online.frames_per_batch=20",
        "online.checkpoint_every=60",
        "eval.every=100",
        "online.log_every=20",
    ]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = run_dir / "checkpoints" / "last.pt"
    deadline = time.time() + 240
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
        if ckpt.is_file():
            state = torch.load(ckpt, weights_only=False)["state"]
            if state["stage"] == "online" and state["env_steps"] >= 60:
                killed_at = state["env_steps"]
                break
    assert killed_at is not None and killed_at < 300, proc.stderr.read()
    time.sleep(0.5)  # let it run past the checkpoint: those steps must not appear twice
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL

    out = subprocess.run(
        cmd + ["resume=true"], capture_output=True, text=True, env=ENV, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    final = torch.load(ckpt, weights_only=False)["state"]
    assert final["stage"] == "done" and final["env_steps"] == 300
    assert _csv_steps(run_dir, "train/loss_q") == list(range(20, 301, 20))
    assert _csv_steps(run_dir, "eval/planner_metric") == [0, 100, 200, 300]
    assert (run_dir / "results.json").is_file() and (run_dir / "learning_curve.png").is_file()


def test_evaluate_cli(minari_root, tmp_path, capsys):
    run_dir = tmp_path / "run"
    args = [*TINY, *data_args(minari_root), f"run_dir={run_dir}", "online.total_steps=20"]
    assert train.main(args + ["online.frames_per_batch=20", "eval.every=20"]) == 0
    capsys.readouterr()
    ckpt = run_dir / "checkpoints" / "last.pt"
    for mode in ("planner", "policy", "bc"):
        assert evaluate_cli.main([f"checkpoint={ckpt}", "episodes=1", f"mode={mode}"]) == 0
        assert f'"mode": "{mode}"' in capsys.readouterr().out
    assert evaluate_cli.main([f"checkpoint={ckpt}", "episodes=1", "mode=bc", "draws=8"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["draws"] == 8
    assert evaluate_cli.main([f"checkpoint={tmp_path / 'nope.pt'}"]) == 2
    assert evaluate_cli.main([f"checkpoint={ckpt}", "mode=x"]) == 2
    assert evaluate_cli.main([f"checkpoint={ckpt}", "mode=planner", "draws=8"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "draws=8 applies to a diffusion policy read alone" in err[2]


@pytest.fixture(scope="module")
def pretrained_checkpoint(minari_root, tmp_path_factory) -> str:
    """``checkpoint=<path>`` of a tiny run stopped after pretraining."""
    run_dir = tmp_path_factory.mktemp("pretrained") / "run"
    args = [*TINY, *data_args(minari_root), f"run_dir={run_dir}", "online.total_steps=0"]
    assert train.main(args) == 0
    return f"checkpoint={run_dir / 'checkpoints' / 'last.pt'}"


def test_evaluate_replaces_planner_settings_and_diagnose_reads_the_critic(
    pretrained_checkpoint, capsys
):
    """``evaluate planner.<setting>=...`` acts with the replaced setting (a bad one is one error
    line); ``diagnose`` compares the critic with the dataset's discounted returns."""
    ckpt = pretrained_checkpoint
    capsys.readouterr()
    prior_only = ["planner.num_prior_samples=16", "planner.terminal=none"]
    assert evaluate_cli.main([ckpt, "episodes=1", *prior_only]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["planner"] == {"planner.num_prior_samples": 16, "planner.terminal": "none"}
    assert evaluate_cli.main([ckpt, "planner.terminal=bogus"]) == 2
    assert capsys.readouterr().err.strip().startswith("evaluate: error: planner.terminal")

    assert diagnose.main([ckpt, "states=50"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["states"] == 50
    for head in ("value", "q"):
        assert -1.0 <= report[head]["spearman"] <= 1.0 and math.isfinite(report[head]["mean"])
    term = report["termination"]  # hopper fails by terminating: the checkpoint has the head
    assert term["terminal_steps"] > 0 and 0.0 <= term["recall"] <= 1.0
    assert 0.0 <= term["false_alarm"] <= 1.0


def test_diagnose_planner_scores_candidates_against_restored_simulator_rollouts(
    pretrained_checkpoint, capsys
):
    """With no tail the true return is the H executed actions' (the restored simulator is
    deterministic: no noise across repeats), and with one elite the planner's plan is its
    top-scored proposal: both gains must then be equal, for either terminal."""
    ckpt = pretrained_checkpoint
    capsys.readouterr()
    planner = ["planner.num_samples=8", "planner.num_prior_samples=8", "planner.num_elites=1"]
    assert diagnose_planner.main([ckpt, "states=3", "tail=0", "every=2", *planner]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (report["states"], report["candidates"], report["horizon"]) == (3, 8, 4)
    assert report["noise"] == 0.0 and report["spread"] > 0
    for terminal in ("value", "none"):
        assert (
            report[terminal]["gain_plan_all_elites"]["mean"]
            != report[terminal]["gain_plan"]["mean"]
        )
        assert report[terminal]["gain_plan"]["mean"] == pytest.approx(
            report[terminal]["gain_top"]["mean"], abs=1e-9
        )
        assert -1.0 <= report[terminal]["spearman"] <= 1.0
    assert report["rewards"]["target"] == pytest.approx(report["dp_return"]["mean"], rel=1e-9)
    for part in ("rewards", "terminal_vs_reached"):
        assert -1.0 <= report[part]["pearson_within"] <= 1.0
    assert report["gain_best"]["mean"] >= max(report["value"]["gain_top"]["mean"], 0.0)
    # a perturbation of 1e-6 leaves the 4 executed steps' returns ranked as they were
    assert report["ceiling_sigma"] == 0.01 and -1.0 <= report["ceiling"] <= 1.0
    assert report["prior_fallback_rate"] == 0.0
    fallback = ["planner.prior_fallback=1e9", "ceiling_sigma=1e-6"]
    assert diagnose_planner.main([ckpt, "states=3", "tail=0", "every=2", *planner, *fallback]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["ceiling"] > 0.99
    assert report["prior_fallback_rate"] == 1.0  # every plan handed to the prior's first draw
    assert diagnose_planner.main([ckpt, "visit=nope"]) == 2


def test_planner_vs_prior_pairs_the_planner_with_the_dp_on_the_same_seeds(
    pretrained_checkpoint, capsys, tmp_path
):
    """benchmarks/planner_vs_prior.py: every variant on the DP alone's reset seeds, the command
    line's planner settings under each variant's own; per-episode numbers kept."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import planner_vs_prior

    out = tmp_path / "step0.json"
    variants = "variants=uniform_draw,sample_norm_fallback,sample_norm_h1"  # h1: its own primer
    args = [pretrained_checkpoint, "episodes=3", variants]
    assert planner_vs_prior.main([*args, f"out={out}", "planner.prior_fallback=1e9"]) == 0
    report = json.loads(out.read_text())
    results = report["results"]
    assert set(results) == {"dp", "uniform_draw", "sample_norm_fallback", "sample_norm_h1"}
    assert report["num_envs"] == 3 and all(len(r["returns"]) == 3 for r in results.values())
    # the command line's planner settings hold where a variant does not set its own
    assert results["uniform_draw"]["prior_fallback_rate"] == 1.0
    assert results["sample_norm_fallback"]["settings"]["planner.prior_fallback"] == 1.0
    assert 0.0 <= results["sample_norm_fallback"]["prior_fallback_rate"] <= 1.0
    assert results["uniform_draw"]["settings"]["planner.num_elites"] > 1
    table = capsys.readouterr().out
    assert "| DP alone |" in table and "| sample_norm_fallback |" in table
    assert planner_vs_prior.main([pretrained_checkpoint, "variants=nope"]) == 2


def test_within_state_correlation_is_not_the_pooled_one():
    """Within each state the estimate follows the target, across states the levels oppose:
    the pooled Pearson is negative, the within-state one (what ranking needs) is 1."""
    estimate = [np.array([0.0, 1.0, 2.0]), np.array([10.0, 11.0, 12.0])]
    target = [np.array([10.0, 11.0, 12.0]), np.array([0.0, 1.0, 2.0])]
    parts = diagnose_planner._compare(estimate, target)
    assert parts["pearson_within"] == pytest.approx(1.0)
    assert parts["pearson"] < -0.9
    assert parts["estimate"] == pytest.approx(6.0) and parts["target"] == pytest.approx(6.0)


def test_correlations_are_nan_on_constant_input_and_rank_ties_by_their_mean():
    x = np.array([1.0, 2.0, 2.0, 3.0])
    assert math.isnan(diagnose.pearson(np.ones(4), x))
    assert math.isnan(diagnose.spearman(x, np.zeros(4)))
    # Ties share rank 1.5, so a monotone copy with the same ties correlates exactly 1.
    assert diagnose.spearman(x, 10 * x + 1) == pytest.approx(1.0)
    assert diagnose.spearman(x, -x) == pytest.approx(-1.0)
    y = np.array([0.0, 1.0, 1.0, 0.0])
    # Ranks (1, 2.5, 2.5, 4) against (1.5, 3.5, 3.5, 1.5): zero by symmetry.
    assert diagnose.spearman(x, y) == pytest.approx(0.0)
    # Hand-computed: ranks (1, 2.5, 2.5, 4) vs (1, 2, 3, 4).
    expected = np.corrcoef([1, 2.5, 2.5, 4], [1, 2, 3, 4])[0, 1]
    assert diagnose.spearman(x, np.arange(4.0)) == pytest.approx(expected)


def test_discounted_returns_leave_out_truncated_tails():
    reward = np.ones(5)
    done = np.array([0, 0, 1, 0, 0], dtype=bool)  # a terminated episode, then a cut-off one
    terminated = np.array([0, 0, 1, 0, 0], dtype=bool)
    returns, complete = diagnose.discounted_returns(reward, done, terminated, gamma=0.5)
    np.testing.assert_allclose(returns, [1.75, 1.5, 1.0, 1.5, 1.0])
    assert complete.tolist() == [True, True, True, False, False]


def test_custom_loop_example():
    runpy.run_path(str(ROOT / "examples" / "custom_loop.py"), run_name="__main__")


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(1200)  # its subprocess alone may take the default 900 s
def test_smoke_preset_as_shipped(minari_root, tmp_path):
    """The smoke preset with no size overrides (about 2 minutes on 2 cores)."""
    start = time.time()
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "preset=smoke", *data_args(minari_root)]
        + [f"runs_root={tmp_path}", "progress=false"],
        capture_output=True,
        text=True,
        env=dict(ENV, OMP_NUM_THREADS="2"),
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "MODIP planner" in out.stdout
    print(f"smoke preset: {time.time() - start:.0f} s")
