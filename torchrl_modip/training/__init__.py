"""Training MODIP end to end: typed config, trainer, checkpoints, evaluation.

Public API: :class:`TrainConfig` (built once from Hydra's dict by the entry points),
:class:`MODIPTrainer` / :func:`train` (its parts built by the ``make_*`` factories, swapped
through :class:`Factories`), :func:`load_policy` / :func:`load_agent` (a checkpoint
back into an acting TorchRL policy), :func:`evaluate`, :func:`save_checkpoint` /
:func:`load_checkpoint` (atomic), :class:`LinearSchedule` (App. C's lambda(t)).
"""

from torchrl_modip.training.agent import MODIPAgent, load_agent, load_policy
from torchrl_modip.training.checkpoint import load_checkpoint, save_checkpoint
from torchrl_modip.training.config import ConfigError, TrainConfig
from torchrl_modip.training.evaluation import EvalResult, evaluate
from torchrl_modip.training.factories import (
    Factories,
    make_agent,
    make_eval_env,
    make_model_loss,
    make_offline_buffer,
    make_optimizers,
)
from torchrl_modip.training.schedules import LinearSchedule
from torchrl_modip.training.state import TrainState
from torchrl_modip.training.tasks import (
    dataset_is_absent,
    ensure_task_dataset,
    load_task_dataset,
    local_dataset_id,
    make_task_env,
)
from torchrl_modip.training.trainer import MODIPTrainer, train

__all__ = [
    "ConfigError",
    "EvalResult",
    "Factories",
    "LinearSchedule",
    "MODIPAgent",
    "MODIPTrainer",
    "TrainConfig",
    "TrainState",
    "dataset_is_absent",
    "ensure_task_dataset",
    "evaluate",
    "load_agent",
    "load_checkpoint",
    "load_policy",
    "load_task_dataset",
    "local_dataset_id",
    "make_agent",
    "make_eval_env",
    "make_model_loss",
    "make_offline_buffer",
    "make_optimizers",
    "make_task_env",
    "save_checkpoint",
    "train",
]
