"""Offline datasets in TorchRL's TED layout, action chunks and the offline/online mixing buffer."""

from torchrl_modip.data.buffer import OfflineOnlineBuffer
from torchrl_modip.data.chunks import add_action_chunks
from torchrl_modip.data.errors import DatasetError
from torchrl_modip.data.loaders import (
    ACTION_ATOL,
    ROBOMIMIC_LOW_DIM_KEYS,
    check_dataset_matches_env,
    dataset_fingerprint,
    flat_observation,
    load_d4rl_hdf5,
    load_minari,
    load_robomimic_hdf5,
    minari_root,
)

__all__ = [
    "ACTION_ATOL",
    "ROBOMIMIC_LOW_DIM_KEYS",
    "DatasetError",
    "OfflineOnlineBuffer",
    "add_action_chunks",
    "check_dataset_matches_env",
    "dataset_fingerprint",
    "flat_observation",
    "load_d4rl_hdf5",
    "load_minari",
    "load_robomimic_hdf5",
    "minari_root",
]
