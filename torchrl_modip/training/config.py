"""The typed training configuration: the one source of every default.

The dataclasses below are the schema. They are registered with Hydra's ConfigStore
(:func:`register_configs`, run on import): ``modip_defaults`` holds every default and the group
``task/`` one entry per task of ``envs.TASKS``; ``configs/config.yaml`` only composes them with
the presets and ablations, which override. The entry points hand Hydra's composed dict to
:meth:`TrainConfig.from_dict` once; every library call after that reads these frozen
dataclasses, so a typo or an out-of-range value is reported once, up front, as one line naming
the key. Typing is done here, not by OmegaConf, so that its messages are those one lines.

Where a library class takes a value as a keyword argument (the world model's sizes, the actor's,
the planner's settings, MODIPLoss's coefficients), its default is written in that class's
signature and the field below reads it from there (:func:`_default`): one place for each value.
Every numeric default names its source on its line (a test checks it): [D] the paper's
Appendix D table, [C] the paper's text (App. C / Sec. 4), [TD-MPC2], [IDQL] or [AFU] their
public code where the paper gives no value, [ours] our choice. The presets in ``configs/preset``
shrink sizes and budgets.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from torchrl_modip.envs import TASKS, DatasetKind, TaskInfo
from torchrl_modip.modules import DiffusionChunkPolicy, GaussianChunkPolicy, LatentWorldModel
from torchrl_modip.objectives import MODIPLoss, TDMPC2PolicyLoss
from torchrl_modip.planners import DPGuidedMPPIPlanner


class ConfigError(ValueError):
    """A bad configuration value; the message is one line naming the key and the problem."""


def _default(owner: Any, name: str) -> Any:
    """The default of ``owner``'s keyword argument ``name``: the library class is where the
    value is written, the config field only names it."""
    return inspect.signature(owner).parameters[name].default


# Episodes recorded when a task's default dataset is missing (ensure_task_dataset): a random
# policy's MuJoCo episodes end after a few dozen steps, kitchen and robosuite ones last 280-450.
_COLLECT_EPISODES = {"mujoco": 300, "kitchen": 20, "robosuite": 20}  # [ours]


@dataclass(frozen=True)
class TaskConfig:
    """Which task, which offline data and how the env is run.

    The task's facts (env, dense or sparse reward, episode length, default dataset and its
    loader) are ``envs.TASKS``'s; ``None`` fields take them from there. ``dataset_kind``
    selects the loader: a Minari id (looked for in ``dataset_root`` or Minari's default root),
    a D4RL hdf5 file or a Robomimic hdf5 file (``dataset`` is then a path).
    ``max_episode_steps`` below the task's own length truncates episodes earlier.
    When a Minari dataset is absent locally and cannot be downloaded, ``make_if_missing``
    records one (:func:`~torchrl_modip.training.ensure_task_dataset`: behaviour
    ``collect_policy``, ``collect_episodes`` episodes, default per suite ``_COLLECT_EPISODES``).
    """

    name: str = "hopper"
    dataset: str | None = None
    dataset_kind: DatasetKind | None = None
    dataset_root: str | None = None  # None: $MINARI_DATASETS_PATH or Minari's default root
    download: bool = True  # try Minari's download when the dataset is not local
    max_episode_steps: int | None = None
    eval_episodes: int = 10  # [ours]
    make_if_missing: bool = True
    collect_policy: str = "random"
    collect_episodes: int | None = None

    def __post_init__(self):
        info = self.info
        facts = {
            "dataset": info.default_dataset,
            "dataset_kind": info.dataset_kind,
            "max_episode_steps": info.max_episode_steps,
            "collect_episodes": _COLLECT_EPISODES[info.suite],
        }
        for name, value in facts.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TaskConfig:
        """Typed, from a dict that an earlier version may have written (``task.sparse``, see
        :func:`_upgrade`); raises :class:`ConfigError` with one line on a bad value."""
        return _build(cls, _upgrade({"task": data})["task"], "task.")

    @property
    def info(self) -> TaskInfo:
        """The task's facts (``envs.TASKS``)."""
        if self.name not in TASKS:
            raise ConfigError(f"task.name: unknown task {self.name!r} (known: {', '.join(TASKS)})")
        return TASKS[self.name]

    @property
    def sparse(self) -> bool:
        """Whether the task's reward is sparse (a fact of the task, not a setting)."""
        return self.info.sparse


@dataclass(frozen=True)
class ModelConfig:
    """Latent world model sizes (``mlp_dim`` also sizes the critic's heads)."""

    latent_dim: int = _default(LatentWorldModel, "latent_dim")  # [D]
    enc_dim: int = _default(LatentWorldModel, "enc_dim")  # [D]
    mlp_dim: int = _default(LatentWorldModel, "mlp_dim")  # [D] dynamics and reward MLPs
    simnorm_dim: int = _default(LatentWorldModel, "simnorm_dim")  # [D]
    # [TD-MPC2] a termination head; None: where the task fails by terminating (TaskInfo)
    termination: bool | None = None
    # [ours] a V_β head (the data's behaviour value) beside the AFU heads: planner.terminal=
    # behaviour_value reads it
    behaviour_value: bool = False


@dataclass(frozen=True)
class PolicyConfig:
    """The actor (``MODIPAgent.actor``): ``kind`` says which chunk policy it holds, the
    diffusion policy or a tanh-Gaussian MLP (the Table 2 ``prior_mlp`` ablation); ``condition``
    what it reads (``modules.PolicyCondition``: the paper's latent, or the latent beside the
    observation)."""

    kind: Literal["diffusion", "gaussian"] = "diffusion"
    # The paper's Eq. (4) reads the latent alone ("latent"): modules.PolicyCondition says why not
    condition: Literal["latent", "latent+observation"] = "latent+observation"  # [ours]
    chunk: int = _default(DiffusionChunkPolicy, "chunk")  # [D] action chunk size
    denoising_steps: int = _default(DiffusionChunkPolicy, "denoising_steps")  # [IDQL] K
    hidden: int = _default(DiffusionChunkPolicy, "hidden")  # [IDQL] LN-ResNet width
    blocks: int = _default(DiffusionChunkPolicy, "blocks")  # [D]
    dropout: float = _default(DiffusionChunkPolicy, "dropout")  # [D]
    emb_dim: int = _default(DiffusionChunkPolicy, "emb_dim")  # [D] diffusion step embedding
    mlp_dim: int = _default(GaussianChunkPolicy, "mlp_dim")  # [ours] TD-MPC2's MLP width
    nll_beta: float = _default(GaussianChunkPolicy, "nll_beta")  # [ours] its BC loss's β-NLL
    ema_decay: float = 0.0  # [ours] 0: the trained DP acts; else its EMA (docs/design.md)


@dataclass(frozen=True)
class PlannerConfig:
    """DP-guided MPPI (Appendix A/D): every field but ``precision`` and ``compile`` is a keyword
    argument of :class:`DPGuidedMPPIPlanner` of the same name, passed on by name
    (``MODIPAgent.planner``), so a new planner setting is one field here.

    ``terminal`` and ``policy_only`` are Table 2/3 ablations. ``precision`` and ``compile`` are
    speed options of the implementation (same algorithm): bfloat16 autocast of the networks and
    torch.compile of the rollout; ``auto``: both where they pay (``runtime.resolve_precision``).
    """

    horizon: int = _default(DPGuidedMPPIPlanner, "horizon")  # [D] execution horizon 1
    num_samples: int = _default(DPGuidedMPPIPlanner, "num_samples")  # [D]
    num_prior_samples: int = _default(DPGuidedMPPIPlanner, "num_prior_samples")  # [ours] N_pi
    num_elites: int = _default(DPGuidedMPPIPlanner, "num_elites")  # [D]
    iterations: int = _default(DPGuidedMPPIPlanner, "iterations")  # [D]
    temperature: float = _default(DPGuidedMPPIPlanner, "temperature")  # [D]
    score_norm: bool = _default(DPGuidedMPPIPlanner, "score_norm")  # [ours] scale-free weights
    pessimism: float | None = _default(DPGuidedMPPIPlanner, "pessimism")  # [ours] None: min V
    prior_fallback: float | None = _default(DPGuidedMPPIPlanner, "prior_fallback")  # [ours]
    termination: bool = _default(DPGuidedMPPIPlanner, "termination")  # [TD-MPC2] read the head
    min_std: float = _default(DPGuidedMPPIPlanner, "min_std")  # [TD-MPC2] std clamp
    max_std: float = _default(DPGuidedMPPIPlanner, "max_std")  # [TD-MPC2]
    terminal: Literal["value", "behaviour_value", "q", "none"] = _default(
        DPGuidedMPPIPlanner, "terminal"
    )
    readout: Literal["mean", "best", "sample"] = _default(DPGuidedMPPIPlanner, "readout")
    policy_only: bool = _default(DPGuidedMPPIPlanner, "policy_only")
    exploration_std: float = _default(DPGuidedMPPIPlanner, "exploration_std")  # [ours]
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    compile: bool | Literal["auto"] = "auto"

    def planner_kwargs(self) -> dict[str, Any]:
        """The fields that are :class:`DPGuidedMPPIPlanner` keyword arguments, by name."""
        kwargs = dataclasses.asdict(self)
        del kwargs["precision"], kwargs["compile"]  # resolved to amp_dtype and compile
        return kwargs


@dataclass(frozen=True)
class LossConfig:
    """MODIPLoss coefficients. ``tau`` is the EMA rate of the target networks.

    ``policy_coupled_targets`` is the Table 4 ablation (TD target through Q(z', pi(z')) instead
    of Eq. (9)). ``rho_means`` and ``indicator_vs`` choose the reading of App. D's "gradient
    reduction rho" in Eqs. (13)-(14) (``objectives.value_advantage_loss``; defaults: AFU's code,
    which learns the optimal value).
    """

    gamma: float = _default(MODIPLoss, "gamma")  # [D]
    rollout_coef: float = _default(MODIPLoss, "rollout_coef")  # [D]
    consistency_coef: float = _default(MODIPLoss, "consistency_coef")  # [D]
    reward_coef: float = _default(MODIPLoss, "reward_coef")  # [D]
    value_coef: float = _default(MODIPLoss, "value_coef")  # [D]
    termination_coef: float = _default(MODIPLoss, "termination_coef")  # [TD-MPC2]
    rho: float = _default(MODIPLoss, "rho")  # [D] "gradient reduction"
    rho_means: Literal["kept", "reduced"] = _default(MODIPLoss, "rho_means")  # [AFU]
    indicator_vs: Literal["target", "q"] = _default(MODIPLoss, "indicator_vs")  # [AFU]
    tau: float = 0.01  # [TD-MPC2] (the paper gives none)
    td_steps: int = _default(MODIPLoss, "td_steps")  # [D] Eq. (9); n > 1: n-step targets [ours]
    policy_coupled_targets: bool = _default(MODIPLoss, "policy_coupled")


@dataclass(frozen=True)
class OptimConfig:
    """Adam; gradient-norm clipping.

    ``sampler`` is how minibatch sequences are drawn within each replay part, which the paper
    does not say (it follows RLPD for the mixing only): ``episode`` (TD-MPC2, episode-uniform)
    or ``transition`` (RLPD, transition-uniform); see ``data.OfflineOnlineBuffer``.
    ``precision``: autocast of the loss forwards (``auto`` as the planner's).
    ``policy_step``: which step of each ``[B, H]`` slice the chunk policy trains on (BC and
    distillation). Slices lie inside one episode, so with ``first`` the last H - 1 steps of every
    episode are never a training state (on 30-step Lift demos: the final lift); ``any`` draws a
    position per slice, so every step is one (an episode's first and last H - 1 steps with
    weights 1/H, ..., (H-1)/H of the others').
    """

    lr: float = 3e-4  # [D]
    batch_size: int = 256  # [D]
    grad_clip: float = 10.0  # [D]
    sampler: Literal["episode", "transition"] = "episode"  # [TD-MPC2]
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    policy_step: Literal["first", "any"] = "any"  # [ours] first: a slice's first step only
    max_nonfinite: int = 10  # [ours] consecutive non-finite (skipped) updates before a stop


@dataclass(frozen=True)
class ScheduleConfig:
    """beta(t) (online fraction of a minibatch) and lambda(t) (BC regulariser), App. C."""

    beta0: float = 0.05  # [D]
    beta_final: float = 0.5  # [D]
    beta_steps: int = 200_000  # [D]
    lambda0: float = 1.0  # [D]
    lambda_final: float = 0.0  # [D]
    lambda_steps: int = 200_000  # [D]


@dataclass(frozen=True)
class OfflineConfig:
    """Offline stage: world model + critic updates, then DP behaviour-cloning updates.

    ``pretrain=False`` is the Table 2 "no offline initialisation" ablation: the world model and
    critic start from scratch online; the DP is still behaviour-cloned (it is the BC baseline).
    """

    pretrain: bool = True
    model_steps: int = 100_000  # [ours] world model + critic updates (the paper gives none)
    bc_steps: int = 100_000  # [ours] DP behaviour-cloning updates
    log_every: int = 1000  # [ours] updates between training-metric log lines
    checkpoint_every: int = 50_000  # [ours] updates between checkpoints (and after each stage)


@dataclass(frozen=True)
class OnlineConfig:
    """Online stage: planner-driven collection and mixed-replay updates.

    ``collector``: ``sync`` collects, then updates; ``async``: a worker collects while the
    learner updates; ``ray``: one Ray actor per env (``ray_address``: ``None`` starts a local
    Ray, ``"auto"`` or ``"host:port"`` joins a running cluster). With ``sync`` and ``async``,
    ``num_envs`` envs are stepped in one process and planned for in one batched call.

    ``reg_targets``: where Eq. (5)'s ``a_reg`` comes from. ``fresh`` (as written): sampled from
    the frozen BC policy at every update. ``stored``: drawn once per step, for the offline steps
    when fine-tuning starts and for each online step when it is stored; the frozen policy's
    samples for a state never change in distribution, and updates skip the sampling (1.28–1.31×
    faster updates, ``benchmarks/update.py``). Fixed when a run starts: a resumed run keeps it.

    ``policy_target``: what the DP learns from during the online stage. ``planner`` (the
    method): Eq. (5), the planner's chunks on ``beta(t)``-mixed batches with the frozen-BC
    regulariser. ``offline``: Eq. (4) on offline-only batches, as in the BC stage, while the
    world model, critic and planner train and collect as usual (the ``bc_continued`` ablation:
    BC trained as long, in the same pipeline, is the control MODIP's DP must beat). ``tdmpc2``:
    TD-MPC2's policy objective (max Q with its entropy bonus and Q scale) on the same batches,
    for a Gaussian prior on the latent (the ``tdmpc2`` ablation: TD-MPC2 from MODIP's pretraining).
    """

    total_steps: int = 1_000_000  # [C] env steps of online fine-tuning (Table 1: 10^6)
    frames_per_batch: int = 10  # [ours] env steps per batch, then its updates
    num_envs: int = 1  # [ours]
    collector: Literal["sync", "async", "ray"] = "sync"
    ray_address: str | None = None
    updates_per_step: float = 1.0  # [TD-MPC2] gradient updates per env step
    reg_targets: Literal["fresh", "stored"] = "fresh"  # [ours]
    policy_target: Literal["planner", "offline", "tdmpc2"] = "planner"  # [ours]
    # policy_target=tdmpc2's entropy bonus (its rho and Q-scale rate: loss.rollout_coef, tau)
    entropy_coef: float = _default(TDMPC2PolicyLoss, "entropy_coef")  # [TD-MPC2]
    online_capacity: int = 1_000_000  # [TD-MPC2] online buffer size
    log_every: int = 1000  # [ours] env steps between training-metric log lines
    checkpoint_every: int = 50_000  # [ours] env steps between checkpoints


@dataclass(frozen=True)
class EvalConfig:
    """Deterministic evaluation on separate envs; ``episodes=None`` uses the task's count."""

    every: int = 50_000  # [ours] env steps between evaluations
    episodes: int | None = None
    modes: tuple[str, ...] = ("policy", "planner")
    # envs whose episodes run together, one policy call per step on their stack; None: all of
    # an evaluation's episodes (up to evaluation.MAX_EVAL_ENVS); 1: one after another
    num_envs: int | None = None  # [ours]


# Settings added with a new default, and the value a run saved before them had: the DP read the
# latent alone (its input size depends on it), and trained on the first step of each slice.
_ADDED_SINCE = {
    ("policy", "condition"): "latent",
    ("optim", "policy_step"): "first",
    ("model", "termination"): False,
}


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs. Built once from Hydra's composed dict by :meth:`from_dict`."""

    task: TaskConfig = field(default_factory=TaskConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    offline: OfflineConfig = field(default_factory=OfflineConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    seed: int = 0
    device: str = "cpu"  # cpu | cuda | cuda:N | mps
    preset: str = "custom"  # set by the preset group (configs/preset)
    recipe: str = "default"  # set by the recipe group (configs/recipe)
    ablation: str = "none"  # set by the ablation group (configs/ablation)
    logger: Literal["csv", "tensorboard", "mlflow", "wandb", "none"] = "csv"
    runs_root: str = "runs"  # runs go to <runs_root>/<task>-<preset>-<ablation>-s<seed>/<time>
    run_dir: str | None = None  # explicit run directory (also: which run resume=true continues)
    resume: bool = False  # continue the latest (or run_dir's) run from its last checkpoint
    # Start after another run's model stage (its checkpoints/pretrained_model.pt): variants that
    # differ only after it (BC steps, schedules, planner, online, eval) share one pretraining.
    init_from: str | None = None
    progress: bool = True  # tqdm progress bars

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build and validate; raises :class:`ConfigError` with one line on any bad value.

        ``data`` may be a config saved by an earlier version (a checkpoint's): renamed keys
        are read under their new names, keys that have since become facts of the task are
        checked against them and dropped (:func:`_upgrade`).
        """
        cfg = _build(cls, _upgrade(data), "")
        _check_ranges(cfg)
        return cfg

    @classmethod
    def from_checkpoint(cls, data: dict[str, Any]) -> TrainConfig:
        """The config a checkpoint saved (``to_dict()``). A setting added since it was written
        takes the value its run had, not today's default (:data:`_ADDED_SINCE`)."""
        for (section, key), value in _ADDED_SINCE.items():
            part = data.get(section, {})
            if key not in part:
                data = {**data, section: {**part, key: value}}
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists): for checkpoints, results and loggers."""
        return _plain(dataclasses.asdict(self))

    def replace(self, **sections: Any) -> TrainConfig:
        """Copy with dotted overrides, e.g. ``cfg.replace(**{"online.total_steps": 10})``."""
        data = self.to_dict()
        for dotted, value in sections.items():
            node = data
            *parents, leaf = dotted.split(".")
            for key in parents:
                node = node[key]
            if leaf not in node:
                raise ConfigError(f"{dotted}: unknown key")
            node[leaf] = value
        return TrainConfig.from_dict(data)


def key_within(key: str, prefixes: Sequence[str]) -> bool:
    """Whether the dotted config ``key`` is one of ``prefixes`` or inside one of those sections
    (``"eval.every"`` is within ``("eval",)``)."""
    return any(key == p or key.startswith(f"{p}.") for p in prefixes)


def _upgrade(data: Any) -> Any:
    """``data`` in the current keys, from a config an earlier version wrote.

    ``policy.prior: diffusion|mlp`` is ``policy.kind: diffusion|gaussian`` (it names the
    actor, not the planner's prior). Top-level ``log_every``/``checkpoint_every`` counted
    updates offline and env steps online: their value goes to both sections' keys.
    ``task.sparse`` (before it was read from ``envs.TASKS``) is accepted when it agrees with
    the task, so old checkpoints resume; otherwise it is a contradiction, reported as one line.
    """
    if not isinstance(data, dict):
        return data
    for key in ("log_every", "checkpoint_every"):
        if key in data:
            data = dict(data)
            value = data.pop(key)
            for section in ("offline", "online"):
                data[section] = {key: value, **data.get(section, {})}
    policy = data.get("policy")
    if isinstance(policy, dict) and "prior" in policy and "kind" not in policy:
        policy = dict(policy)
        prior = policy.pop("prior")
        data = {**data, "policy": {**policy, "kind": {"mlp": "gaussian"}.get(prior, prior)}}
    task = data.get("task")
    if not isinstance(task, dict) or "sparse" not in task:
        return data
    task = dict(task)
    sparse = task.pop("sparse")
    info = TaskConfig(name=task.get("name", TaskConfig.name)).info
    if sparse != info.sparse:
        kind = "sparse" if info.sparse else "dense"
        raise ConfigError(
            f"task.sparse: task {info.name} has {kind} rewards (a fact of the task, not a "
            f"setting), got {sparse!r}"
        )
    return {**data, "task": task}


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


def _build(cls: type, data: Any, path: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{path}{unknown[0]}: unknown key (known: {', '.join(sorted(names))})")
    kwargs = {}
    for name in names & set(data):
        kwargs[name] = _coerce(hints[name], data[name], f"{path}{name}")
    return cls(**kwargs)


def _coerce(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key + ".")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, key)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{key}: bad value {value!r}")
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(
                f"{key}: must be one of {', '.join(map(str, choices))}, got {value!r}"
            )
        return value
    if origin is tuple:
        if isinstance(value, str) or not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (item,) = typing.get_args(tp)[:1]
        return tuple(_coerce(item, v, f"{key}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {tp}")  # pragma: no cover - programming error


# (key, predicate, message) checked after typing; one line per failure.
_POSITIVE = "must be > 0"
_RANGES: list[tuple[str, Any, str]] = [
    ("task.max_episode_steps", lambda v: v > 0, _POSITIVE),
    ("task.eval_episodes", lambda v: v > 0, _POSITIVE),
    ("task.collect_episodes", lambda v: v > 0, _POSITIVE),
    ("model.latent_dim", lambda v: v > 0, _POSITIVE),
    ("model.enc_dim", lambda v: v > 0, _POSITIVE),
    ("model.mlp_dim", lambda v: v > 0, _POSITIVE),
    ("model.simnorm_dim", lambda v: v > 0, _POSITIVE),
    ("policy.chunk", lambda v: v > 0, _POSITIVE),
    ("policy.denoising_steps", lambda v: v > 0, _POSITIVE),
    ("policy.hidden", lambda v: v > 0, _POSITIVE),
    ("policy.blocks", lambda v: v > 0, _POSITIVE),
    ("policy.dropout", lambda v: 0.0 <= v < 1.0, "must be in [0, 1)"),
    ("policy.nll_beta", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]"),
    ("policy.ema_decay", lambda v: 0.0 <= v < 1.0, "must be in [0, 1)"),
    ("planner.horizon", lambda v: v > 0, _POSITIVE),
    ("planner.num_samples", lambda v: v > 0, _POSITIVE),
    ("planner.num_prior_samples", lambda v: v >= 0, "must be >= 0"),
    ("planner.num_elites", lambda v: v > 0, _POSITIVE),
    ("planner.iterations", lambda v: v > 0, _POSITIVE),
    ("planner.temperature", lambda v: v > 0, _POSITIVE),
    ("planner.min_std", lambda v: v >= 0, "must be >= 0"),
    ("planner.exploration_std", lambda v: v >= 0, "must be >= 0"),
    ("loss.gamma", lambda v: 0.0 < v <= 1.0, "must be in (0, 1]"),
    ("loss.rollout_coef", lambda v: 0.0 < v <= 1.0, "must be in (0, 1]"),
    ("loss.rho", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]"),
    ("loss.tau", lambda v: 0.0 < v <= 1.0, "must be in (0, 1]"),
    ("loss.td_steps", lambda v: v >= 1, "must be >= 1"),
    ("planner.pessimism", lambda v: v is None or v >= 0, "must be >= 0 (or null)"),
    ("planner.prior_fallback", lambda v: v is None or v >= 0, "must be >= 0 (or null)"),
    ("optim.lr", lambda v: v > 0, _POSITIVE),
    ("optim.batch_size", lambda v: v > 0, _POSITIVE),
    ("optim.grad_clip", lambda v: v > 0, _POSITIVE),
    ("optim.max_nonfinite", lambda v: v > 0, _POSITIVE),
    ("schedule.beta0", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]"),
    ("schedule.beta_final", lambda v: 0.0 <= v <= 1.0, "must be in [0, 1]"),
    ("schedule.beta_steps", lambda v: v > 0, _POSITIVE),
    ("schedule.lambda_steps", lambda v: v > 0, _POSITIVE),
    ("offline.model_steps", lambda v: v >= 0, "must be >= 0"),
    ("offline.bc_steps", lambda v: v >= 0, "must be >= 0"),
    ("online.total_steps", lambda v: v >= 0, "must be >= 0"),
    ("online.frames_per_batch", lambda v: v > 0, _POSITIVE),
    ("online.num_envs", lambda v: v > 0, _POSITIVE),
    ("online.updates_per_step", lambda v: v >= 0, "must be >= 0"),
    ("online.online_capacity", lambda v: v > 0, _POSITIVE),
    ("eval.every", lambda v: v > 0, _POSITIVE),
    ("eval.episodes", lambda v: v is None or v > 0, _POSITIVE),
    ("eval.num_envs", lambda v: v is None or v > 0, _POSITIVE),
    ("eval.modes", lambda v: set(v) <= {"policy", "planner"}, "may only hold policy, planner"),
    ("offline.log_every", lambda v: v > 0, _POSITIVE),
    ("offline.checkpoint_every", lambda v: v > 0, _POSITIVE),
    ("online.log_every", lambda v: v > 0, _POSITIVE),
    ("online.checkpoint_every", lambda v: v > 0, _POSITIVE),
    ("device", lambda v: v == "cpu" or v.startswith(("cuda", "mps")), "must be cpu, cuda[:i], mps"),
]


def _check_ranges(cfg: TrainConfig) -> None:
    for key, ok, message in _RANGES:
        value: Any = cfg
        for part in key.split("."):
            value = getattr(value, part)
        if not ok(value):
            raise ConfigError(f"{key}: {message}, got {value!r}")
    p = cfg.planner
    if p.num_elites > p.num_samples:
        raise ConfigError(
            f"planner.num_elites: must be <= planner.num_samples ({p.num_samples}), "
            f"got {p.num_elites}"
        )
    if p.num_prior_samples > p.num_samples:
        raise ConfigError(
            f"planner.num_prior_samples: must be <= planner.num_samples ({p.num_samples}), "
            f"got {p.num_prior_samples}"
        )
    if p.min_std > p.max_std:
        raise ConfigError(f"planner.min_std: must be <= planner.max_std, got {p.min_std}")
    if p.terminal == "behaviour_value" and not cfg.model.behaviour_value:
        raise ConfigError(
            "planner.terminal: behaviour_value reads the critic's V_β head, which this run does "
            "not train; set model.behaviour_value=true"
        )
    if cfg.policy.condition != "latent":  # the observation exists only at real states
        samples_imagined = {
            f"planner.horizon={p.horizon} > policy.chunk={cfg.policy.chunk}": (
                p.horizon > cfg.policy.chunk
            ),
            "planner.terminal=q": p.terminal == "q",
            "loss.policy_coupled_targets=true": cfg.loss.policy_coupled_targets,
            "online.policy_target=tdmpc2": cfg.online.policy_target == "tdmpc2",
        }
        imagined = [name for name, on in samples_imagined.items() if on]
        if imagined:
            raise ConfigError(
                f"policy.condition={cfg.policy.condition}: {imagined[0]} samples the policy at "
                "imagined latents, where there is no observation; use policy.condition=latent"
            )
    if cfg.online.policy_target == "tdmpc2" and cfg.policy.kind != "gaussian":
        raise ConfigError(
            "online.policy_target: tdmpc2 differentiates reparameterised draws of the Gaussian "
            f"prior; use policy.kind=gaussian, got policy.kind={cfg.policy.kind}"
        )
    if cfg.online.total_steps % cfg.online.frames_per_batch:
        raise ConfigError(
            f"online.total_steps: must be a multiple of online.frames_per_batch "
            f"({cfg.online.frames_per_batch}), got {cfg.online.total_steps}"
        )
    if cfg.online.frames_per_batch % cfg.online.num_envs:  # each env steps as often
        raise ConfigError(
            f"online.frames_per_batch: must be a multiple of online.num_envs "
            f"({cfg.online.num_envs}), got {cfg.online.frames_per_batch}"
        )


def _online_updates(*, _root_: Any) -> int:
    # at least 1: a schedule's span must be positive, also for a pretraining-only run
    return max(1, round(_root_.online.total_steps * _root_.online.updates_per_step))


def register_configs() -> None:
    """Register the schema with Hydra's ConfigStore: ``modip_defaults`` (every default of
    :class:`TrainConfig`) and the group ``task/`` (one entry per task of ``envs.TASKS``, its
    facts filled in), which ``configs/config.yaml`` composes.

    The nodes are plain dicts of the defaults, not the dataclasses: OmegaConf cannot type
    ``Literal`` fields nor merge into frozen dataclasses, and :meth:`TrainConfig.from_dict`
    types the composed dict with one-line messages. Hydra's struct mode still refuses any key
    the schema lacks.
    """
    store = ConfigStore.instance()
    store.store(name="modip_defaults", node=TrainConfig().to_dict())
    # ${online_updates:}: the run's online updates, for schedules that span the whole run
    # (configs/recipe/competent.yaml), so they follow online.total_steps when it is overridden.
    OmegaConf.register_new_resolver("online_updates", _online_updates, replace=True)
    for name in TASKS:
        store.store(group="task", name=name, node=_plain(dataclasses.asdict(TaskConfig(name))))


register_configs()
