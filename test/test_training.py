"""Training: typed config, schedules, atomic checkpoints, the trainer end to end (real MuJoCo and
kitchen envs, datasets recorded in the test), every ablation switch, and load_policy."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import json
import os
from pathlib import Path

import pytest
import torch
import yaml
from conftest import TINY
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_modip.data import DatasetError, OfflineOnlineBuffer
from torchrl_modip.envs import TASKS, task_info
from torchrl_modip.evaluate import parse_args as evaluate_args
from torchrl_modip.evaluate import run as evaluate_run
from torchrl_modip.modules import GaussianChunkPolicy, get_chunk_policy
from torchrl_modip.nn import Mish
from torchrl_modip.objectives import MODIPLoss
from torchrl_modip.planners import DPGuidedMPPIPlanner
from torchrl_modip.planners.fused import FusedLatentRollout
from torchrl_modip.runtime import resolve_precision
from torchrl_modip.training import (
    ConfigError,
    Factories,
    LinearSchedule,
    MODIPTrainer,
    TrainConfig,
    ensure_task_dataset,
    load_checkpoint,
    load_policy,
    make_task_env,
    save_checkpoint,
)
from torchrl_modip.training import checkpoint as checkpoint_mod
from torchrl_modip.training import config as config_mod
from torchrl_modip.training.agent import MODIPAgent, load_agent
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.config import PlannerConfig, TaskConfig
from torchrl_modip.training.recording import collect
from torchrl_modip.training.setup import make_collect_env

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def compose_cfg(*overrides: str) -> TrainConfig:
    with initialize_config_dir(str(CONFIG_DIR), version_base=None):
        cfg = compose("config", overrides=list(overrides))
    return TrainConfig.from_dict(OmegaConf.to_container(cfg, resolve=True))


def hopper_cfg(root: Path, tmp_path: Path, *overrides: str) -> TrainConfig:
    return compose_cfg(
        "preset=smoke",
        "task=hopper",
        f"task.dataset_root={root}",
        "task.dataset=test/hopper/random-v0",
        f"runs_root={tmp_path}",
        *TINY,
        *overrides,
    )


# ---------------------------------------------------------------------------- config
_OBS_COND = {"policy": {"condition": "latent+observation"}}


def test_config_defaults_are_appendix_d():
    cfg = compose_cfg("preset=paper")
    assert cfg.optim.lr == 3e-4 and cfg.optim.batch_size == 256 and cfg.optim.grad_clip == 10.0
    assert (cfg.schedule.beta0, cfg.schedule.beta_final, cfg.schedule.beta_steps) == (
        0.05,
        0.5,
        200_000,
    )
    assert (cfg.schedule.lambda0, cfg.schedule.lambda_final) == (1.0, 0.0)
    p = cfg.planner
    assert (p.horizon, p.num_samples, p.num_elites, p.iterations, p.temperature) == (
        4,
        512,
        64,
        6,
        0.01,
    )
    assert cfg.online.total_steps == 1_000_000
    assert cfg == TrainConfig.from_dict(cfg.to_dict())


@pytest.mark.parametrize(
    "data, key",
    [
        ({"planner": {"num_samples": "abc"}}, "planner.num_samples"),
        ({"planner": {"terminal": "x"}}, "planner.terminal"),
        ({"planner": {"readout": "median"}}, "planner.readout"),
        ({"planner": {"terminal": "behaviour_value"}}, "planner.terminal"),
        ({"optim": {"lr": -1}}, "optim.lr"),
        ({"planner": {"nope": 1}}, "planner.nope"),
        ({"offline": {"pretrain": "yes"}}, "offline.pretrain"),
        ({"planner": {"num_elites": 1000}}, "planner.num_elites"),
        ({"task": {"name": "nope"}}, "task.name"),
        ({"task": {"sparse": True}}, "task.sparse"),
        ({"online": {"total_steps": 150, "frames_per_batch": 100}}, "online.total_steps"),
        ({"online": {"frames_per_batch": 1000, "num_envs": 3}}, "online.frames_per_batch"),
        ({"policy": {"condition": "observation"}}, "policy.condition"),
        (_OBS_COND | {"planner": {"terminal": "q"}}, "policy.condition"),
        (_OBS_COND | {"planner": {"horizon": 8}}, "policy.condition"),
        (_OBS_COND | {"loss": {"policy_coupled_targets": True}}, "policy.condition"),
        (_OBS_COND | {"online": {"policy_target": "tdmpc2"}}, "policy.condition"),
        (
            {"policy": {"condition": "latent"}, "online": {"policy_target": "tdmpc2"}},
            "online.policy_target",
        ),
    ],
)
def test_config_errors_are_one_line_naming_the_key(data, key):
    with pytest.raises(ConfigError) as info:
        TrainConfig.from_dict(data)
    message = str(info.value)
    assert message.startswith(key) and "\n" not in message


def test_config_replace():
    cfg = TrainConfig().replace(**{"online.total_steps": 2000, "seed": 3})
    assert cfg.online.total_steps == 2000 and cfg.seed == 3
    with pytest.raises(ConfigError):
        cfg.replace(**{"online.nope": 1})


@pytest.mark.parametrize(
    "ablation, check",
    [
        ("policy_only", lambda c: c.planner.policy_only),
        ("terminal_q", lambda c: c.planner.terminal == "q"),
        ("prior_mlp", lambda c: c.policy.kind == "gaussian"),
        ("no_offline_pretrain", lambda c: not c.offline.pretrain),
        ("policy_coupled_targets", lambda c: c.loss.policy_coupled_targets),
        ("bc_continued", lambda c: c.online.policy_target == "offline"),
        (
            "tdmpc2",
            lambda c: (
                (c.policy.kind, c.policy.condition, c.policy.chunk) == ("gaussian", "latent", 1)
                and c.planner.terminal == "q"
                and c.loss.policy_coupled_targets
                and c.online.policy_target == "tdmpc2"
            ),
        ),
    ],
)
def test_ablation_groups(ablation, check):
    cfg = compose_cfg(f"ablation={ablation}")
    assert check(cfg) and cfg.ablation == ablation


def test_competent_recipe_plans_from_the_dp_and_ramps_over_the_run():
    """recipe=competent: every candidate from the prior, whatever the budget; beta/lambda span
    the run's online updates (total_steps x updates_per_step), the preset's sizes untouched."""
    default = compose_cfg()
    cfg = compose_cfg("recipe=competent", "online.total_steps=20000", "planner.num_samples=64")
    assert cfg.recipe == "competent" and default.recipe == "default"
    assert cfg.planner.num_prior_samples == cfg.planner.num_samples == 64
    p = cfg.planner  # one draw executed, by weights on normalised scores
    assert (p.readout, p.score_norm, p.temperature) == ("sample", True, 0.5)
    assert default.planner.num_prior_samples < default.planner.num_samples
    s = cfg.schedule
    assert (s.beta0, s.beta_final, s.beta_steps, s.lambda_steps) == (0.05, 0.5, 10_000, 10_000)
    paper = compose_cfg("recipe=competent", "preset=paper")
    assert paper.schedule.beta_steps == paper.online.total_steps  # 1 update per step
    assert paper.model == compose_cfg("preset=paper").model
    assert compose_cfg("recipe=competent", "online.total_steps=0").schedule.beta_steps == 1


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_config_is_valid(task):
    """``task=<name>`` is the task's TaskConfig, its facts read from envs.TASKS."""
    cfg = compose_cfg(f"task={task}")
    info = TASKS[task]
    assert cfg.task == TaskConfig(name=task) and cfg.task.sparse == info.sparse
    assert (cfg.task.dataset, cfg.task.dataset_kind, cfg.task.max_episode_steps) == (
        info.default_dataset,
        info.dataset_kind,
        info.max_episode_steps,
    )


def test_config_of_an_earlier_version_still_loads():
    """Checkpoints keep ``cfg.to_dict()``: a config saved with ``task.sparse`` (now a fact of the
    task) loads when it agrees with the task and is refused by name when it does not; the old
    ``policy.prior: diffusion|mlp`` is read as ``policy.kind: diffusion|gaussian``; the old
    top-level ``log_every``/``checkpoint_every`` as both sections' keys; a checkpoint without
    ``policy.condition`` keeps the latent its actor was built for, one without
    ``optim.policy_step`` the first steps it trained on."""
    old = TrainConfig().to_dict()
    old["policy"]["prior"] = old["policy"].pop("kind")
    assert TrainConfig.from_dict(old) == TrainConfig()
    old["policy"]["prior"] = "mlp"
    assert TrainConfig.from_dict(old).policy.kind == "gaussian"
    old = TrainConfig().to_dict()
    old["task"]["sparse"] = False
    assert TrainConfig.from_dict(old) == TrainConfig()
    old["task"]["sparse"] = True
    with pytest.raises(ConfigError, match=r"^task.sparse: task hopper has dense rewards"):
        TrainConfig.from_dict(old)
    assert TaskConfig.from_dict({"name": "lift", "sparse": True}) == TaskConfig(name="lift")
    old = TrainConfig().to_dict()
    for section in ("offline", "online"):  # top-level cadences counted both units
        del old[section]["log_every"], old[section]["checkpoint_every"]
    cfg = TrainConfig.from_dict({**old, "log_every": 7, "checkpoint_every": 70})
    assert (cfg.offline.log_every, cfg.online.log_every) == (7, 7)
    assert (cfg.offline.checkpoint_every, cfg.online.checkpoint_every) == (70, 70)
    old = TrainConfig().to_dict()  # before policy.condition: the DP read the latent alone
    del old["policy"]["condition"]
    assert TrainConfig.from_checkpoint(old).policy.condition == "latent"
    assert TrainConfig.from_dict(old).policy.condition == "latent+observation"
    old = TrainConfig().to_dict()  # before optim.policy_step: the slices' first steps
    del old["optim"]["policy_step"]
    assert TrainConfig.from_checkpoint(old).optim.policy_step == "first"
    assert TrainConfig.from_dict(old).optim.policy_step == "any"
    old = TrainConfig().to_dict()  # before model.termination: no termination head
    del old["model"]["termination"]
    assert TrainConfig.from_checkpoint(old).model.termination is False
    assert TrainConfig.from_dict(old).model.termination is None


@pytest.mark.parametrize(
    "task, setting, head",
    [
        ("hopper", None, True),
        ("halfcheetah", None, False),
        ("lift", None, False),
        ("hopper", False, False),
        ("halfcheetah", True, True),
    ],
)
def test_termination_head_where_the_task_fails_by_terminating(task, setting, head):
    """``model.termination=null`` builds the head for tasks that end on a failure (a fact of
    the task); an explicit setting overrides it."""
    cfg = TrainConfig.from_dict({"task": {"name": task}, "model": {"termination": setting}})
    info = task_info(task)
    agent = MODIPAgent(cfg, sum(n for _, n in info.obs_layout), 3)
    assert (agent.world_model.termination_head is not None) == head


# ---------------------------------------------------------------------------- schedules
def test_lambda_schedule_app_c():
    lam = LinearSchedule(1.0, 0.0, 200_000)
    assert lam(0) == 1.0 and lam(100_000) == pytest.approx(0.5) and lam(10**7) == 0.0


# ---------------------------------------------------------------------------- datasets
def test_missing_default_dataset_is_recorded_once(tmp_path, capsys):
    """The task's absent default dataset is recorded locally (collect_policy, collect_episodes)
    and reused by the next call; a dataset the user named is never replaced."""
    task = dataclasses.replace(
        TrainConfig().task,
        dataset_root=str(tmp_path),
        download=False,
        collect_episodes=2,
        max_episode_steps=20,
    )
    local, data = ensure_task_dataset(task, seed=0)
    assert local.dataset == "local/hopper/random2-v0" and local.dataset_kind == "minari"
    assert int(data.get("episode").unique().numel()) == 2
    assert "recording 2 episodes" in capsys.readouterr().out
    again, same = ensure_task_dataset(task, seed=0)
    assert again == local and torch.equal(same.get("action"), data.get("action"))
    assert "using local dataset local/hopper/random2-v0" in capsys.readouterr().out
    with pytest.raises(DatasetError, match="not found"):
        ensure_task_dataset(task, explicit=True)


# ---------------------------------------------------------------------------- checkpoints
def test_checkpoint_roundtrip_and_crash_mid_write(tmp_path, monkeypatch):
    path = tmp_path / "ckpt" / "last.pt"
    save_checkpoint({"step": 1, "w": torch.arange(3)}, path)

    def torn_save(obj, f, *args, **kwargs):
        f.write(b"partial bytes of a checkpoint")
        raise KeyboardInterrupt("crash mid-write")

    monkeypatch.setattr(checkpoint_mod.torch, "save", torn_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint({"step": 2}, path)
    monkeypatch.undo()
    state = load_checkpoint(path)
    assert state["step"] == 1 and torch.equal(state["w"], torch.arange(3))
    assert sorted(os.listdir(path.parent)) == ["last.pt"]
    # A process killed mid-write leaves its temporary file: the checkpoint is still the old one.
    (path.parent / f".last.pt.tmp-{os.getpid() + 1}").write_bytes(b"torn")
    assert load_checkpoint(path)["step"] == 1
    save_checkpoint({"step": 3}, path)
    assert load_checkpoint(path)["step"] == 3


# ---------------------------------------------------------------------------- end to end
def _check_run(run_dir: Path, results: dict, total_steps: int) -> None:
    assert results["env_steps"] == total_steps
    saved = json.loads((run_dir / "results.json").read_text())
    assert saved["bc"] is not None and saved["modip"] is not None and saved["policy"]
    assert (run_dir / "learning_curve.png").stat().st_size > 0
    assert (run_dir / "config.yaml").is_file()
    for stage in ("model_pretrain_s", "bc_pretrain_s", "collection_s", "finetune_s", "eval_s"):
        assert saved["stage_times_s"][stage] > 0
    scalars = next((run_dir / "logs").glob("*/scalars"))
    steps = [int(line.split(",")[0]) for line in (scalars / "train/loss_q.csv").open()]
    assert steps == sorted(set(steps)) and steps[-1] == total_steps
    assert (scalars / "eval/planner_metric.csv").is_file()


def test_a_factory_swaps_one_part(minari_root, tmp_path):
    """``Factories(make_optimizers=...)`` replaces the optimizers only: the updates step and
    clip the swapped ones' parameters, every other part is the default factories'."""
    built = []

    def sgd(cfg, model_loss, actor):
        model_params = [p for p in model_loss.parameters() if p.requires_grad]
        built.append((torch.optim.SGD(model_params, lr=0.1), torch.optim.SGD(actor.parameters())))
        return built[-1]

    trainer = MODIPTrainer(
        hopper_cfg(minari_root, tmp_path), factories=Factories(make_optimizers=sgd)
    )
    updater = trainer.agent.updater
    assert (updater.model_optim, updater.policy_optim) == built[0]
    assert updater.model_params == built[0][0].param_groups[0]["params"]
    assert isinstance(trainer.buffer, OfflineOnlineBuffer) and trainer.eval_env.batch_size == ()
    before = [p.detach().clone() for p in updater.model_params]
    trainer.agent.update_model(trainer.buffer.sample(0))
    moved = [not torch.equal(a, p) for a, p in zip(before, updater.model_params, strict=True)]
    assert any(moved)


def test_smoke_end_to_end_hopper(minari_root, tmp_path):
    cfg = hopper_cfg(minari_root, tmp_path)
    trainer = MODIPTrainer(cfg)
    results = trainer.train()
    _check_run(trainer.run_dir, results, 40)
    ckpt = load_checkpoint(trainer.run_dir / "checkpoints" / "last.pt")
    assert ckpt["state"]["stage"] == "done" and ckpt["buffer"]["online"] is not None
    assert {"world_model", "critic", "actor", "bc_actor", "bc_encoder"} <= set(ckpt["agent"])
    assert any(k.startswith("target_") for k in ckpt["model_loss"])
    # The checkpoint acts again as a TorchRL policy (what collect policy=<checkpoint> uses).
    for mode in ("planner", "policy", "bc"):
        policy = load_policy(trainer.run_dir / "checkpoints" / "last.pt", mode=mode)
        env = make_task_env(cfg.task, seed=1)
        rollout = env.rollout(5, policy)
        assert rollout["action"].abs().max() <= 1.0


def test_bc_policy_is_frozen_whole(minari_root, tmp_path):
    """Online updates move the encoder, not the BC policy: its actions on fixed observations are
    the same bit for bit as when it was frozen, and ``evaluate mode=bc`` on the final checkpoint
    replays the step-0 BC evaluation of results.json episode for episode."""
    cfg = hopper_cfg(minari_root, tmp_path, "eval.episodes=2")
    trainer = MODIPTrainer(cfg)
    agent, obs = trainer.agent, torch.randn(7, trainer.agent.obs_dim)
    frozen, freeze = {}, agent.freeze_bc

    def freeze_and_record():
        freeze()
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.random.fork_rng():
            torch.manual_seed(3)  # the DP's readout is a seeded sample
            frozen["actions"] = agent.policy(bc=True)(TensorDict(observation=obs))["action_chunk"]
        frozen["encoder"] = [p.detach().clone() for p in agent.world_model.encoder.parameters()]

    agent.freeze_bc = freeze_and_record
    results = trainer.train()
    encoder = list(agent.world_model.encoder.parameters())
    assert any(not torch.equal(p, q) for p, q in zip(encoder, frozen["encoder"]))
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.random.fork_rng():
        torch.manual_seed(3)
        actions = agent.policy(bc=True)(TensorDict(observation=obs))["action_chunk"]
    assert torch.equal(actions, frozen["actions"])

    replay = evaluate_run(
        str(trainer.run_dir / "checkpoints" / "last.pt"),
        mode="bc",
        seed=cfg.seed + 10_000,
        episodes=2,
    )
    assert replay["returns"] == results["bc"]["returns"]
    assert replay["lengths"] == results["bc"]["lengths"]


def test_ema_of_the_dp_acts_and_survives_a_checkpoint(minari_root, tmp_path):
    """policy.ema_decay > 0: the planner's prior and the policy alone are the EMA, which starts
    at BC and takes one lerp per online update (buffers copied); a checkpoint restores it, and
    without the option the trained actor acts."""
    agent = MODIPAgent(hopper_cfg(minari_root, tmp_path), obs_dim=11, action_dim=3)
    assert agent.actor_ema is None and agent.acting_actor is agent.actor
    assert "actor_ema" not in agent.agent_state()

    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path, "policy.ema_decay=0.9"))
    agent, calls = trainer.agent, []
    assert agent.acting_actor is agent.actor_ema
    assert trainer.eval_planner.prior is get_chunk_policy(agent.actor_ema)
    update_ema = agent.update_ema
    agent.update_ema = lambda: (calls.append(1), update_ema())
    results = trainer.train()
    assert len(calls) == results["updates"] > 0
    ema, actor, bc = (
        torch.cat([p.detach().flatten() for p in m.parameters()])
        for m in (agent.actor_ema, agent.actor, agent.bc_actor)
    )
    assert not torch.equal(ema, actor) and not torch.equal(ema, bc)
    # one lerp, checked against its formula
    before = ema.clone()
    update_ema()
    after = torch.cat([p.detach().flatten() for p in agent.actor_ema.parameters()])
    torch.testing.assert_close(after, 0.9 * before + 0.1 * actor)
    for ema_buffer, buffer in zip(agent.actor_ema.buffers(), agent.actor.buffers(), strict=True):
        assert torch.equal(ema_buffer, buffer)

    ckpt = trainer.run_dir / "checkpoints" / "last.pt"
    loaded, _ = load_agent(ckpt)
    torch.testing.assert_close(
        torch.cat([p.flatten() for p in loaded.actor_ema.parameters()]), before
    )
    acting = load_policy(ckpt, mode="policy").module[-1]
    torch.testing.assert_close(torch.cat([p.flatten() for p in acting.parameters()]), before)
    trained = load_policy(ckpt, mode="policy", ema=False).module[-1]  # `evaluate ema=false`
    torch.testing.assert_close(torch.cat([p.flatten() for p in trained.parameters()]), actor)
    assert evaluate_args([f"checkpoint={ckpt}", "ema=false"])["ema"] is False
    with pytest.raises(ConfigError, match="policy.ema_decay"):
        compose_cfg("policy.ema_decay=1.0")


def test_sparse_task_kitchen(tmp_path):
    root = tmp_path / "minari"
    collect("kitchen-complete", "test/kitchen/random-v0", 1, root=root, seed=0)
    cfg = compose_cfg(
        "preset=smoke",
        "task=kitchen-complete",
        f"task.dataset_root={root}",
        "task.dataset=test/kitchen/random-v0",
        f"runs_root={tmp_path}",
        *TINY,
    )
    trainer = MODIPTrainer(cfg)
    assert trainer.agent.world_model.sparse_reward
    results = trainer.train()
    assert results["metric"] == "success_rate"
    assert 0.0 <= results["modip"]["success_rate"] <= 1.0
    assert results["env_steps"] == 40


def test_same_seed_same_run(minari_root, tmp_path):
    """Seeds make runs reproducible on CPU: two runs of one config give the same results."""
    runs = [
        MODIPTrainer(hopper_cfg(minari_root, tmp_path / str(i), f"seed={seed}")).train()
        for i, seed in enumerate((3, 3, 4))
    ]
    for key in ("bc", "modip", "policy", "history"):
        assert runs[0][key] == runs[1][key], key
    assert runs[0]["history"] != runs[2]["history"]  # and the seed matters


def test_agent_update_owns_the_online_update(minari_root, tmp_path):
    """``MODIPAgent.update(batch, step)`` is the whole online update: the model and the DP both
    step, the regulariser is weighted by ``lambda(step)`` (not by a counter of its own), and an
    agent rebuilt only to act names what it lacks."""
    cfg = hopper_cfg(minari_root, tmp_path, "schedule.lambda0=1.0", "schedule.lambda_final=0.2")
    trainer = MODIPTrainer(cfg)
    agent = trainer.agent
    agent.freeze_bc()
    nets = (agent.world_model, agent.critic, agent.actor)
    before = [[p.detach().clone() for p in net.parameters()] for net in nets]
    for step, expected in ((cfg.schedule.lambda_steps, 0.2), (0, 1.0)):
        metrics = agent.update(trainer.buffer.sample(0), step)
        assert metrics["lambda"] == pytest.approx(expected)
        assert metrics["skipped_model"] == metrics["skipped_policy"] == 0.0
    for net, old in zip(nets, before):
        assert any(not torch.equal(a, p) for a, p in zip(old, net.parameters()))
    assert trainer.state.updates == 0  # the loop's counter is the trainer's
    trainer.save()
    acting, _ = load_agent(trainer.run_dir / "checkpoints" / "last.pt")
    with pytest.raises(RuntimeError, match="no losses or optimizers"):
        acting.update(trainer.buffer.sample(0), 0)


def test_coupled_targets_read_the_policy_online_only(minari_root, tmp_path, monkeypatch):
    """``loss.policy_coupled_targets``: the model stage, which runs before BC, trains on
    Eq. (9)'s targets; online updates bootstrap through the policy."""
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path, "ablation=policy_coupled_targets"))
    chunk_policy = get_chunk_policy(trainer.agent.actor)
    calls = []
    sample = chunk_policy.sample_chunks
    monkeypatch.setattr(
        chunk_policy, "sample_chunks", lambda *a, **k: calls.append(1) or sample(*a, **k)
    )
    batch = trainer.buffer.sample(0)
    trainer.agent.update_model(batch)
    assert calls == []
    trainer.agent.freeze_bc()
    trainer.agent.update(batch, 0)
    assert len(calls) >= 1


def test_fused_planner_sees_every_optimizer_step(minari_root, tmp_path):
    """After online updates the planner's fused evaluator scores with the updated weights (the
    optimizer must bump the parameters' version counters; fused Adam does not)."""
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path))
    trainer.agent.freeze_bc()
    wm = trainer.agent.world_model
    fused = FusedLatentRollout(wm, trainer.agent.critic)  # as planner.compile=true uses it
    z = wm.encode(torch.randn(8, trainer.agent.obs_dim)).detach()
    actions = torch.rand(1, 8, trainer.agent.action_dim) * 2 - 1
    for _ in range(3):
        with torch.no_grad():
            rewards, _, _ = fused.rollout(z, actions)
            torch.testing.assert_close(rewards[0], wm.reward(z, actions[0]).squeeze(-1))
        trainer._online_update()


def test_compiled_bfloat16_planner_follows_training(minari_root, tmp_path):
    """``planner.compile=true planner.precision=bfloat16`` runs the whole loop on the fused,
    compiled evaluator, which scores with the networks' current weights."""
    cfg = hopper_cfg(minari_root, tmp_path, "planner.compile=true", "planner.precision=bfloat16")
    trainer = MODIPTrainer(cfg)
    results = trainer.train()
    assert results["env_steps"] == 40 and results["updates"] == 20
    fused, wm = trainer.eval_planner._fused, trainer.agent.world_model
    assert fused is not None and fused.compile  # the fast path, not the protocol loop
    z = wm.encode(torch.randn(32, trainer.agent.obs_dim)).detach()
    actions = torch.rand(cfg.planner.horizon, 32, trainer.agent.action_dim) * 2 - 1
    with torch.no_grad():
        for _ in range(2):  # as trained, then after an update of the reward head
            rewards, z_end, _ = fused.rollout(z, actions)
            zk = z
            for reward, a in zip(rewards, actions):
                expected = wm.reward(zk, a).squeeze(-1)
                torch.testing.assert_close(reward, expected, atol=0.05, rtol=0.05)
                zk = wm.next(zk, a)
            torch.testing.assert_close(z_end.float(), zk, atol=0.05, rtol=0.05)
            wm.reward_head[-1].bias.add_(1.0)


@pytest.mark.parametrize(
    "ablation",
    [
        "policy_only",
        "terminal_q",
        "prior_mlp",
        "no_offline_pretrain",
        "policy_coupled_targets",
        "bc_continued",
        "tdmpc2",
    ],
)
def test_every_ablation_runs(minari_root, tmp_path, ablation):
    cfg = hopper_cfg(
        minari_root,
        tmp_path,
        f"ablation={ablation}",
        "online.total_steps=20",
        "eval.every=20",
        "eval.modes=[planner]",
    )
    results = MODIPTrainer(cfg).train()
    assert results["ablation"] == ablation and results["env_steps"] == 20
    assert results["updates"] == 10  # updates_per_step 0.5 of the smoke preset


def test_bc_continued_clones_offline_data_only(minari_root, tmp_path):
    """``ablation=bc_continued``: online, the DP's step is Eq. (4) on offline-only batches (no
    regulariser), while the model step reads the beta-mixed batch with online rows."""
    cfg = hopper_cfg(minari_root, tmp_path, "ablation=bc_continued", "online.reg_targets=stored")
    trainer = MODIPTrainer(cfg)
    trainer.train()
    assert "bc_action_chunk" not in trainer.buffer.step_keys  # no Eq. (5) targets drawn
    seen = []
    updater = trainer.agent.updater
    policy_update, model_update = updater.policy_update, updater.update_model

    def record_policy(batch, loss_module):
        seen.append(("policy", bool(batch.get("is_online").any()), loss_module))
        return policy_update(batch, loss_module)

    def record_model(batch):
        seen.append(("model", bool(batch.get("is_online").any()), None))
        return model_update(batch)

    updater.policy_update, updater.update_model = record_policy, record_model
    before = [p.detach().clone() for p in trainer.agent.actor.parameters()]
    metrics = trainer._online_update()
    assert [(part, online) for part, online, _ in seen] == [("model", True), ("policy", False)]
    assert seen[1][2] is updater.bc_loss and updater.bc_loss.reg_policy is None
    assert "loss_diffusion_reg" not in metrics and "lambda" not in metrics
    after = list(trainer.agent.actor.parameters())
    assert any(not torch.equal(b, a) for b, a in zip(before, after))  # the DP still trains


def test_tdmpc2_trains_its_prior_on_its_objective_and_resumes_its_scale(minari_root, tmp_path):
    """``ablation=tdmpc2``: online, the Gaussian prior's step is TD-MPC2's objective (logged as
    ``loss_policy``; no distillation, no regulariser) at the latents of all H + 1 states of each
    slice; the Q scale is saved with the checkpoint and restored on resume."""
    cfg = hopper_cfg(minari_root, tmp_path, "ablation=tdmpc2", f"run_dir={tmp_path / 'run'}")
    trainer = MODIPTrainer(cfg)
    trainer.train()
    scalars = next((tmp_path / "run" / "logs").glob("*/scalars"))
    logged = [float(line.split(",")[1]) for line in (scalars / "train/loss_policy.csv").open()]
    assert logged and torch.isfinite(torch.tensor(logged)).all()
    assert not (scalars / "train/loss_diffusion.csv").exists()
    updater = trainer.agent.updater
    seen, encode = [], trainer.agent.world_model.encode
    trainer.agent.world_model.encode = lambda obs: seen.append(obs.shape) or encode(obs)
    before = [p.detach().clone() for p in trainer.agent.actor.parameters()]
    metrics = trainer._online_update()
    assert "loss_policy" in metrics and "loss_diffusion" not in metrics and "lambda" not in metrics
    horizon = cfg.planner.horizon
    assert seen[-1] == (cfg.optim.batch_size, horizon + 1, trainer.agent.obs_dim)
    after = list(trainer.agent.actor.parameters())
    assert any(not torch.equal(b, a) for b, a in zip(before, after))
    assert "bc_action_chunk" not in trainer.buffer.step_keys  # no Eq. (5) targets
    updater.tdmpc2_loss.scale.value.fill_(3.0)
    trainer.save()
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["policy_scale"]
    resumed = MODIPTrainer(cfg.replace(resume=True))
    assert resumed.agent.updater.tdmpc2_loss.scale.value.item() == 3.0


@pytest.mark.parametrize("policy_step", ["first", "any"])
def test_policy_trains_on_every_position_of_the_slices(minari_root, tmp_path, policy_step):
    """``optim.policy_step=any``: the chunk policy's training states come from every position of
    the ``[B, H]`` slices (so an episode's last H - 1 steps too); ``first``: position 0 only."""
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path, f"optim.policy_step={policy_step}"))
    wm, seen = trainer.agent.world_model, []
    encode = wm.encode

    def record(obs):
        seen.append(obs)
        return encode(obs)

    wm.encode = record
    positions = set()
    for _ in range(5):
        batch = trainer.buffer.sample(0)
        seen.clear()
        trainer.agent.update_bc(batch)
        hit = (batch.get("observation") == seen[0][:, None]).all(-1)  # [B, H]
        assert (hit.sum(1) >= 1).all()
        positions |= set(hit.float().argmax(1).tolist())
    horizon = batch.shape[1]
    assert positions == ({0} if policy_step == "first" else set(range(horizon)))


def test_resume_continues_to_the_same_final_step(minari_root, tmp_path):
    """In-process resume from a mid-online checkpoint (the SIGKILL test is in test_example)."""
    cfg = hopper_cfg(minari_root, tmp_path, "run_dir=" + str(tmp_path / "run"))
    trainer = MODIPTrainer(cfg)
    trainer.train()
    first = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    resumed = MODIPTrainer(cfg.replace(resume=True))
    assert resumed.state.stage == "done" and resumed.state.env_steps == 40
    assert resumed.train()["env_steps"] == 40
    assert first["state"]["updates"] == resumed.state.updates


def test_init_from_shares_the_model_stage(minari_root, tmp_path):
    """A run started from another run's ``pretrained_model.pt`` with the same settings is that
    run (same losses, evaluations and updates); one with a later-stage change (more BC steps,
    no regulariser) starts from the same networks; a change to the pretraining is refused."""
    first = hopper_cfg(minari_root, tmp_path, "run_dir=" + str(tmp_path / "first"))
    done = MODIPTrainer(first).train()
    pretrained = tmp_path / "first" / "checkpoints" / "pretrained_model.pt"
    ckpt = load_checkpoint(pretrained)
    assert (ckpt["state"]["stage"], ckpt["state"]["stage_step"]) == ("bc", 0)
    assert ckpt["state"]["timings"]["model_pretrain_s"] > 0

    same = first.replace(run_dir=str(tmp_path / "same"), init_from=str(pretrained))
    again = MODIPTrainer(same).train()
    assert again["history"] == done["history"]
    assert not (tmp_path / "same" / "checkpoints" / "pretrained_model.pt").exists()
    assert yaml.safe_load((tmp_path / "same" / "config.yaml").read_text())["init_from"] == str(
        pretrained
    )

    variant = same.replace(
        run_dir=str(tmp_path / "variant"), **{"offline.bc_steps": 20, "schedule.lambda0": 0.0}
    )
    trainer = MODIPTrainer(variant)
    start = load_agent(pretrained)[0].world_model.state_dict()
    for key, value in trainer.agent.world_model.state_dict().items():
        assert torch.equal(value, start[key]), key
    assert trainer.train()["history"][0]["policy"] != done["history"][0]["policy"]

    # The MLP prior (Table 2) from the DP run's model stage: the same world model and critic
    # (the model stage never calls the actor), a fresh Gaussian actor, a whole run.
    prior = MODIPTrainer(
        same.replace(
            run_dir=str(tmp_path / "prior"), ablation="prior_mlp", **{"policy.kind": "gaussian"}
        )
    )
    assert isinstance(get_chunk_policy(prior.agent.actor), GaussianChunkPolicy)
    shared = load_agent(pretrained)[0]
    for name in ("world_model", "critic"):
        start = getattr(shared, name).state_dict()
        for key, value in getattr(prior.agent, name).state_dict().items():
            assert torch.equal(value, start[key]), (name, key)
    assert prior.state.stage == "bc" and prior.state.timings["model_pretrain_s"] > 0
    assert prior.train()["env_steps"] == first.online.total_steps

    with pytest.raises(ConfigError, match=r"model\.latent_dim \(20 -> 24\)"):
        MODIPTrainer(same.replace(run_dir=str(tmp_path / "bad"), **{"model.latent_dim": 24}))
    with pytest.raises(ConfigError, match="not the end of a model stage"):
        MODIPTrainer(same.replace(init_from=str(tmp_path / "first" / "checkpoints" / "last.pt")))
    with pytest.raises(ConfigError, match="init_from: .*pretrained_model.pt"):
        MODIPTrainer(same.replace(init_from=str(tmp_path / "missing.pt")))


def test_stored_regulariser_targets(minari_root, tmp_path):
    """``online.reg_targets=stored``: every offline and online step carries a chunk drawn from
    the frozen BC policy, the updates use it without sampling that policy, a resumed run
    draws the offline ones again, and a resume may not switch back to ``fresh``."""
    cfg = hopper_cfg(
        minari_root, tmp_path, "run_dir=" + str(tmp_path / "run"), "online.reg_targets=stored"
    )
    trainer = MODIPTrainer(cfg)
    trainer.train()
    key, chunk = "bc_action_chunk", (cfg.policy.chunk, trainer.agent.action_dim)
    for part in (trainer.buffer.offline_buffer, trainer.buffer.online_buffer):
        targets = part[:][key]
        assert targets.shape[-2:] == chunk and targets.abs().max() <= 1.0
        assert targets.std() > 0
    reg_policy = trainer.agent.updater.distill_loss.reg_policy
    reg_policy.sample_chunks = None  # an update that sampled would fail
    assert torch.isfinite(trainer._online_update()["loss_diffusion_reg"])

    longer = cfg.replace(resume=True, **{"online.total_steps": 60})
    resumed = MODIPTrainer(longer)
    assert resumed.train()["env_steps"] == 60
    assert key in resumed.buffer.step_keys and key in resumed.buffer.online_buffer[:].keys()
    fresh = longer.replace(**{"online.reg_targets": "fresh", "online.total_steps": 80})
    with pytest.raises(ConfigError, match="online.reg_targets=stored"):
        MODIPTrainer(fresh).train()


def test_policy_conditioned_on_latent_and_observation(minari_root, tmp_path):
    """``policy.condition=latent+observation``: the actor, the frozen BC policy and the
    planner's prior all read ``[h(s), s]``, and the checkpoint acts in every mode."""
    cfg = hopper_cfg(minari_root, tmp_path, "policy.condition=latent+observation")
    trainer = MODIPTrainer(cfg)
    results = trainer.train()
    agent = trainer.agent
    _check_run(trainer.run_dir, results, 40)
    assert get_chunk_policy(agent.actor).cond_dim == cfg.model.latent_dim + agent.obs_dim
    obs = torch.randn(3, agent.obs_dim)
    cond = agent.bc_condition(obs)
    assert torch.equal(cond[:, cfg.model.latent_dim :], obs)
    seen = []
    sample = trainer.eval_planner._sample_chunks
    trainer.eval_planner._sample_chunks = lambda c, n: seen.append(c) or sample(c, n)
    trainer.eval_planner.plan(obs)
    assert torch.equal(seen[0][:, cfg.model.latent_dim :], obs)
    for mode in ("planner", "policy", "bc"):
        policy = load_policy(trainer.run_dir / "checkpoints" / "last.pt", mode=mode)
        rollout = make_task_env(cfg.task, seed=1).rollout(5, policy)
        assert rollout["action"].abs().max() <= 1.0


@pytest.mark.slow
def test_multi_env_collection(minari_root, tmp_path):
    """``online.num_envs=2``: both envs step in one process and are planned for in one batched
    planner call per step (observations [2, obs_dim]); the online part stores both streams."""
    cfg = hopper_cfg(minari_root, tmp_path, "online.num_envs=2")
    trainer = MODIPTrainer(cfg)
    batches = []
    original = DPGuidedMPPIPlanner.forward

    def recording(planner, tensordict):
        batches.append(tuple(tensordict.batch_size))
        return original(planner, tensordict)

    DPGuidedMPPIPlanner.forward = recording
    try:
        results = trainer.train()
    finally:
        DPGuidedMPPIPlanner.forward = original
    assert results["env_steps"] == 40 and results["updates"] == 20
    assert (2,) in batches and batches.count((2,)) >= 20  # 40 frames = 20 batched calls
    assert trainer.buffer.online_buffer is not None


SOURCE_TAGS = ("[D]", "[C]", "[TD-MPC2]", "[IDQL]", "[AFU]", "[ours]")


def _untagged_defaults(*classes) -> list[str]:
    """Numeric fields of config dataclasses whose definition line names no source."""
    untagged = []
    for cls in classes:
        lines = inspect.getsource(cls).splitlines()
        for f in dataclasses.fields(cls):
            if isinstance(f.default, bool) or not isinstance(f.default, int | float):
                continue
            (line,) = [line for line in lines if line.strip().startswith(f"{f.name}:")]
            if not any(tag in line for tag in SOURCE_TAGS):
                untagged.append(f"{cls.__name__}.{f.name}")
    return untagged


@dataclasses.dataclass
class _Untagged:
    steps: int = 5
    rate: float = 0.5  # [ours]


def test_every_numeric_default_names_its_source():
    """Each numeric default of the config sections says where it comes from (App. D, the
    paper's text, TD-MPC2, IDQL, AFU or our choice) on its line in training/config.py, the one
    place defaults are written (config.yaml only composes)."""
    sections = [type(getattr(TrainConfig(), f.name)) for f in dataclasses.fields(TrainConfig)]
    sections = [cls for cls in sections if dataclasses.is_dataclass(cls)]
    assert len(sections) == 10 and _untagged_defaults(*sections) == []
    assert _untagged_defaults(_Untagged) == ["_Untagged.steps"]
    assert (
        "[ours]" in inspect.getsource(config_mod).split("_COLLECT_EPISODES = ")[1].splitlines()[0]
    )


def test_config_yaml_only_composes():
    """configs/ writes no default of its own: config.yaml is a defaults list, and the composed
    config with the sizes presets left out is exactly TrainConfig()'s defaults."""
    assert set(yaml.safe_load((CONFIG_DIR / "config.yaml").read_text())) == {"defaults"}
    composed = compose_cfg("preset=paper").to_dict()
    defaults = TrainConfig(preset="paper").to_dict()
    paper = yaml.safe_load((CONFIG_DIR / "preset" / "paper.yaml").read_text())
    assert {k: v for k, v in composed.items() if k not in paper} == {
        k: v for k, v in defaults.items() if k not in paper
    }
    assert composed["loss"]["rho"] == 0.8 == inspect.signature(MODIPLoss).parameters["rho"].default


def test_fast_update_path_learns_the_same(minari_root, tmp_path):
    """Fused Adam and our Mish (the update's fast path here) give the losses of per-tensor Adam
    and ATen's Mish over 20 updates from one seed, within float rounding (rtol 1e-3)."""
    losses = []
    for fast in (True, False):
        torch.manual_seed(0)
        trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path / str(fast)))
        if not fast:
            for module in trainer.agent.modules():
                for name, child in module.named_children():
                    if isinstance(child, Mish):
                        setattr(module, name, torch.nn.Mish())
            updater = trainer.agent.updater
            updater.model_optim = torch.optim.Adam(updater.model_params, lr=3e-4)
            updater.policy_optim = torch.optim.Adam(updater.policy_params, lr=3e-4)
        trainer.agent.freeze_bc()
        torch.manual_seed(1)
        run = [trainer._online_update() for _ in range(20)]
        losses.append({k: torch.stack([m[k] for m in run]) for k in run[0] if k.startswith("loss")})
    for key in losses[0]:
        torch.testing.assert_close(losses[0][key], losses[1][key], rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize(
    "precision, compile, device, expected",
    [
        ("float32", "auto", "cpu", (None, False)),
        ("bfloat16", False, "cpu", (torch.bfloat16, False)),
        ("float32", True, "cpu", (None, True)),
        ("auto", "auto", "cuda", (torch.bfloat16, True)),
    ],
)
def test_resolve_precision(precision, compile, device, expected):
    dtype, compiled, note = resolve_precision(precision, compile, device)
    assert (dtype, compiled) == expected
    assert note.startswith("bfloat16" if dtype else "float32")


def test_auto_precision_follows_the_machine(monkeypatch):
    """auto: bfloat16 + compile only on a CPU with AMX and a C++ compiler (or CUDA)."""
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert resolve_precision("auto", "auto", "cpu")[:2] == (None, False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert resolve_precision("auto", "auto", "cpu")[:2] == (torch.bfloat16, True)
    monkeypatch.setattr("shutil.which", lambda name: None)
    dtype, compiled, note = resolve_precision("auto", "auto", "cpu")
    assert (dtype, compiled) == (None, False) and "compiler" in note


def test_every_planner_setting_reaches_the_planner_by_name():
    """A PlannerConfig field is a DPGuidedMPPIPlanner argument of the same name: changed in the
    config, it is changed on the built planner, with no other code naming it."""
    defaults = PlannerConfig()
    changed = {
        "horizon": 3,
        "num_samples": 40,
        "num_prior_samples": 5,
        "num_elites": 6,
        "iterations": 2,
        "temperature": 0.5,
        "min_std": 0.1,
        "max_std": 1.5,
        "terminal": "q",
        "readout": "sample",
        "policy_only": True,
        "exploration_std": 0.3,
        "score_norm": True,
        "termination": False,
    }
    heads = {"pessimism": 2.0, "prior_fallback": 1.0}  # read the V heads: terminal "value"
    assert set(changed) | set(heads) == set(defaults.planner_kwargs())
    for group, extra in ((changed, {"policy.condition": "latent"}), (heads, {})):  # terminal q
        assert all(getattr(defaults, key) != value for key, value in group.items())
        settings = {f"planner.{k}": v for k, v in group.items()}
        cfg = TrainConfig().replace(**settings, **extra)
        planner = MODIPAgent(cfg, obs_dim=11, action_dim=3).planner(cfg.planner)
        assert {key: getattr(planner, key) for key in group} == group


def test_async_collector_acts_with_the_learners_new_weights():
    """online.collector=async: the worker's planner receives the weights after every update
    round; each collected step carries the version of the weights that planned it."""
    cfg = compose_cfg("preset=smoke", *TINY)
    agent = MODIPAgent(cfg, obs_dim=11, action_dim=3)
    planner = agent.planner(cfg.planner)
    primer = planner.make_primer()
    env_fns = [functools.partial(make_collect_env, cfg.task, 0, primer)]
    collector = OnlineCollector(
        "async",
        env_fns,
        planner,
        frames_per_batch=10,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    versions = []
    try:
        for i, batch in enumerate(collector):
            versions.append(batch["policy_version"].unique().tolist())
            collector.sync(i + 1)  # as the trainer does after each update round
            if i == 5:
                break
    finally:
        collector.shutdown()
    # every batch after the first two was planned with weights sent after an update round
    assert versions[0] == [0] and all(max(v) >= i - 1 for i, v in enumerate(versions)), versions
    assert OnlineCollector.staleness(batch, 6) == 6 - batch["policy_version"].double().mean()
