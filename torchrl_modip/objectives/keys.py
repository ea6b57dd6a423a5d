"""Reading a loss's input keys with an error that says which key is missing and how to set it."""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule


def read_key(
    loss: LossModule, tensordict: TensorDictBase, field: str, *, under: str | None = None
) -> Tensor:
    """``tensordict[loss.tensor_keys.<field>]`` (under ``"next"`` if ``under="next"``).

    A missing key raises a ``KeyError`` naming the key, the keys present and the ``set_keys``
    call that points the loss at another key, instead of failing later on ``None``.
    """
    key: NestedKey = getattr(loss.tensor_keys, field)
    full_key = key if under is None else (under, *((key,) if isinstance(key, str) else key))
    value = tensordict.get(full_key, None)
    if value is None:
        present = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
        raise KeyError(
            f"{type(loss).__name__} reads {field} from key {full_key!r}, which the input does not "
            f"have (keys: {', '.join(present)}). Write it upstream, or point the loss at your key "
            f"with loss.set_keys({field}=<key>)."
        )
    return value
