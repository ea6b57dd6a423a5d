"""Reading a loss's input keys (``tensor_keys``) with :func:`torchrl_modip.keys.require_key`."""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from torchrl_modip.keys import require_key


def read_key(
    loss: LossModule, tensordict: TensorDictBase, field: str, *, under: str | None = None
) -> Tensor:
    """``tensordict[loss.tensor_keys.<field>]`` (under ``"next"`` if ``under="next"``).

    A missing key raises a ``KeyError`` naming the key, the keys present and the ``set_keys``
    call that points the loss at another key.
    """
    key: NestedKey = getattr(loss.tensor_keys, field)
    full_key = key if under is None else (under, *((key,) if isinstance(key, str) else key))
    return require_key(
        tensordict,
        full_key,
        f"{type(loss).__name__} reads {field}",
        f"Write it upstream, or point the loss at your key with loss.set_keys({field}=<key>).",
    )
