"""One check for the TensorDict keys a module reads: a missing key raises a ``KeyError`` that
names it, lists the keys present and says how to point the reader at another key.

Why: ``TensorDict.get`` of a missing key hands ``None`` on, and the reader fails later with an
unrelated message (``'NoneType' object has no attribute 'detach'``); mismatched defaults (an
actor reading ``"observation"`` fed ``"latent"``) are the usual cause.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor


def require_key(tensordict: TensorDictBase, key: NestedKey, reader: str, fix: str) -> Tensor:
    """``tensordict[key]``, or a ``KeyError``: "<reader> from <key>, which the input does not
    have (keys: ...). <fix>"."""
    value = tensordict.get(key, None)
    if value is None:
        present = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
        raise KeyError(
            f"{reader} from {key!r}, which the input does not have "
            f"(keys: {', '.join(present)}). {fix}"
        )
    return value
