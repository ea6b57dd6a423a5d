"""The typed training configuration.

Hydra lives only in the entry points: they compose ``configs/`` into a plain dict and call
:meth:`TrainConfig.from_dict` once. Every library call after that reads these frozen dataclasses,
so a typo or an out-of-range value is reported once, up front, as one line naming the key.
Defaults are those of ``configs/config.yaml``, whose comments give each value's source (App. D,
TD-MPC2, IDQL, AFU or our choice); the presets in ``configs/preset`` shrink them.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from torchrl_modip.envs import TASKS


class ConfigError(ValueError):
    """A bad configuration value; the message is one line naming the key and the problem."""


@dataclass(frozen=True)
class TaskConfig:
    """Which task, which offline data and how the env is run.

    ``dataset_kind`` selects the loader: a Minari id (looked for in ``dataset_root`` or Minari's
    default root), a D4RL hdf5 file or a Robomimic hdf5 file (``dataset`` is then a path).
    """

    name: str = "hopper"
    dataset: str = "mujoco/hopper/medium-v0"
    dataset_kind: Literal["minari", "d4rl_hdf5", "robomimic_hdf5"] = "minari"
    dataset_root: str | None = None
    download: bool = True
    sparse: bool = False
    max_episode_steps: int = 1000
    eval_episodes: int = 10
    # What to do when a Minari dataset is absent locally and cannot be downloaded: record one
    # with ``torchrl_modip.collect`` (behaviour ``collect_policy``, ``collect_episodes`` episodes).
    make_if_missing: bool = True
    collect_policy: str = "random"
    collect_episodes: int = 100


@dataclass(frozen=True)
class ModelConfig:
    """Latent world model sizes (Appendix D: encoder 256, latent 50, MLP 512, SimNorm 5)."""

    latent_dim: int = 50
    enc_dim: int = 256
    mlp_dim: int = 512
    simnorm_dim: int = 5


@dataclass(frozen=True)
class PolicyConfig:
    """The chunk policy: the diffusion policy, or the Gaussian MLP prior (Table 2 ablation)."""

    prior: Literal["diffusion", "mlp"] = "diffusion"
    chunk: int = 4
    denoising_steps: int = 5
    hidden: int = 256
    blocks: int = 3
    dropout: float = 0.1
    emb_dim: int = 256
    mlp_dim: int = 512


@dataclass(frozen=True)
class PlannerConfig:
    """DP-guided MPPI (Appendix A/D). ``terminal`` and ``policy_only`` are Table 2 ablations."""

    horizon: int = 4
    num_samples: int = 512
    num_prior_samples: int = 24
    num_elites: int = 64
    iterations: int = 6
    temperature: float = 0.01
    min_std: float = 0.05
    max_std: float = 2.0
    terminal: Literal["value", "q", "none"] = "value"
    policy_only: bool = False
    exploration_std: float = 0.0
    # Speed options of the planner implementation (same algorithm): bfloat16 autocast of the
    # networks and torch.compile of the rollout; auto: both where they pay (runtime.fast_bfloat16).
    precision: Literal["auto", "float32", "bfloat16"] = "auto"
    compile: bool | Literal["auto"] = "auto"


@dataclass(frozen=True)
class LossConfig:
    """MODIPLoss coefficients (Appendix D). ``tau`` is the EMA rate of the target networks.

    The paper does not give the EMA rate; 0.01 is TD-MPC2's. ``policy_coupled_targets`` is the
    Table 4 ablation (TD target through Q(z', pi(z')) instead of Eq. (9)). ``rho_means`` and
    ``indicator_vs`` choose the reading of App. D's "gradient reduction rho" in Eqs. (13)–(14)
    (``objectives.value_advantage_loss``; defaults: AFU's code, which learns the optimal value).
    """

    gamma: float = 0.99
    rollout_coef: float = 0.99
    consistency_coef: float = 4.0
    reward_coef: float = 0.5
    value_coef: float = 0.1
    rho: float = 0.8
    rho_means: Literal["kept", "reduced"] = "kept"
    indicator_vs: Literal["target", "q"] = "target"
    tau: float = 0.01
    policy_coupled_targets: bool = False


@dataclass(frozen=True)
class OptimConfig:
    """Adam, lr 3e-4, batch 256, gradient-norm clipping 10 (Appendix D).

    ``sampler`` is how minibatch sequences are drawn within each replay part, which the paper
    does not say (it follows RLPD for the mixing only): ``episode`` (TD-MPC2, episode-uniform)
    or ``transition`` (RLPD, transition-uniform); see ``data.OfflineOnlineBuffer``.
    """

    lr: float = 3e-4
    batch_size: int = 256
    grad_clip: float = 10.0
    sampler: Literal["episode", "transition"] = "episode"
    precision: Literal["auto", "float32", "bfloat16"] = "auto"  # autocast of the loss forwards
    max_nonfinite: int = 10  # consecutive updates with a non-finite loss/gradient before a stop


@dataclass(frozen=True)
class ScheduleConfig:
    """beta(t) (online fraction of a minibatch) and lambda(t) (BC regulariser), App. C."""

    beta0: float = 0.05
    beta_final: float = 0.5
    beta_steps: int = 200_000
    lambda0: float = 1.0
    lambda_final: float = 0.0
    lambda_steps: int = 200_000


@dataclass(frozen=True)
class OfflineConfig:
    """Offline stage: world model + critic updates, then DP behaviour-cloning updates.

    ``pretrain=False`` is the Table 2 "no offline initialisation" ablation: the world model and
    critic start from scratch online; the DP is still behaviour-cloned (it is the BC baseline).
    """

    pretrain: bool = True
    model_steps: int = 100_000
    bc_steps: int = 100_000


@dataclass(frozen=True)
class OnlineConfig:
    """Online stage: planner-driven collection and mixed-replay updates."""

    total_steps: int = 1_000_000
    frames_per_batch: int = 1000
    num_envs: int = 1
    collector: Literal["sync", "async", "ray"] = "sync"
    ray_address: str | None = None  # collector=ray: None starts a local Ray; "auto", "host:port"
    updates_per_step: float = 1.0
    online_capacity: int = 1_000_000


@dataclass(frozen=True)
class EvalConfig:
    """Deterministic evaluation on separate envs; ``episodes=None`` uses the task's count."""

    every: int = 50_000
    episodes: int | None = None
    modes: tuple[str, ...] = ("policy", "planner")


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
    device: str = "cpu"
    preset: str = "custom"
    ablation: str = "none"
    logger: Literal["csv", "tensorboard", "mlflow", "wandb", "none"] = "csv"
    runs_root: str = "runs"
    run_dir: str | None = None
    resume: bool = False
    checkpoint_every: int = 50_000
    log_every: int = 1000
    progress: bool = True

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build and validate; raises :class:`ConfigError` with one line on any bad value."""
        cfg = _build(cls, data, "")
        _check_ranges(cfg)
        return cfg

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
    ("eval.modes", lambda v: set(v) <= {"policy", "planner"}, "may only hold policy, planner"),
    ("checkpoint_every", lambda v: v > 0, _POSITIVE),
    ("log_every", lambda v: v > 0, _POSITIVE),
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
    if cfg.online.total_steps % cfg.online.frames_per_batch:
        raise ConfigError(
            f"online.total_steps: must be a multiple of online.frames_per_batch "
            f"({cfg.online.frames_per_batch}), got {cfg.online.total_steps}"
        )
    if cfg.task.name not in TASKS:
        raise ConfigError(f"task.name: unknown task {cfg.task.name!r} (known: {', '.join(TASKS)})")
    info = TASKS[cfg.task.name]
    if cfg.task.sparse != info.sparse:
        kind = "sparse" if info.sparse else "dense"
        raise ConfigError(
            f"task.sparse: task {info.name} has {kind} rewards, got {cfg.task.sparse}"
        )
