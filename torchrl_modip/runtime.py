"""Process-level settings and machine facts for fast planning and updates.

:func:`fast_bfloat16` says whether bfloat16 + ``torch.compile`` pays on a device (CUDA, or a CPU
with AMX and a C++ compiler for inductor); :func:`resolve_precision` turns the configs'
``precision``/``compile`` settings (``auto`` by default) into what runs. On CPUs without AMX,
bfloat16 matmuls are emulated: measured on this project's AVX2 machine, a bfloat16 update took
about 10x the float32 one, so ``auto`` keeps float32 there.

:func:`keep_freed_memory` (called by the entry points, not by the library): why: a plan
allocates and frees a few hundred activation buffers of ~1 MiB (every matmul and fused kernel
writes a fresh one; PyTorch has no caching allocator on CPU). glibc's malloc hands
buffers of that size back to the kernel when they are freed (``mmap`` chunks, or by trimming the
heap top), so the next plan takes a page fault for every 4 KiB page again. Measured with the
paper's planner budget on the 2-vCPU machine: 270 to 29,000 minor faults per plan depending on
the process's heap history, and plans 1.2–1.5× slower; with freed memory kept, 0 faults.

:class:`StopSignals` and :class:`RunStopped` are how every long-running entry point (the MODIP
trainer, the SAC behaviour trainer, RLPD) stops on SIGTERM/SIGINT: at a step boundary, with a
checkpoint, in one line and exit code 128 + the signal.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import shutil
import signal
import threading
from collections.abc import Callable

import torch

__all__ = [
    "RunStopped",
    "StopSignals",
    "fast_bfloat16",
    "keep_freed_memory",
    "resolve_precision",
]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's largest accepted value on 64-bit systems


def keep_freed_memory(trim_threshold: int = 1 << 30) -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the kernel.

    Allocations up to 32 MiB come from the heap, and up to ``trim_threshold`` bytes of free
    heap are kept. Larger allocations, such as replay buffers, are still mapped and unmapped on
    their own. Returns ``False`` where the C library is not glibc (macOS, musl: nothing is
    changed) or refuses a value.
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trim = min(trim_threshold, 2**31 - 1)  # an int, as mallopt takes it
    kept = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)
    return bool(kept and mallopt(_M_TRIM_THRESHOLD, trim))


def fast_bfloat16(device: str | torch.device) -> tuple[bool, str]:
    """Whether bfloat16 autocast and ``torch.compile`` are the fast path on ``device``, and why."""
    device = torch.device(device)
    if device.type == "cuda":
        return True, "CUDA"
    if device.type != "cpu":
        return False, f"{device.type} device"
    if not torch.cpu._is_amx_tile_supported():
        return False, f"CPU without AMX ({torch.backends.cpu.get_cpu_capability()})"
    if shutil.which("g++") is None and shutil.which("c++") is None:
        return False, "no C++ compiler for torch.compile"
    return True, "CPU with AMX and a C++ compiler"


def resolve_precision(
    precision: str, compile: bool | str, device: str | torch.device
) -> tuple[torch.dtype | None, bool, str]:
    """``(autocast dtype or None for float32, compile?, one-line note)`` for a setting.

    ``precision``: ``auto`` (bfloat16 where :func:`fast_bfloat16` says so), ``float32`` or
    ``bfloat16``; ``compile``: ``auto`` (on where bfloat16 is fast) or a bool.
    """
    fast, why = fast_bfloat16(device)
    bf16 = precision == "bfloat16" or (precision == "auto" and fast)
    compiled = fast if compile == "auto" else bool(compile)
    note = f"{'bfloat16' if bf16 else 'float32'}, {'compiled' if compiled else 'eager'} ({why})"
    return (torch.bfloat16 if bf16 else None), compiled, note


class RunStopped(SystemExit):
    """The run stopped before its end; ``str()`` is the one line that says why.

    A ``SystemExit`` so that an entry point which does not catch it exits with ``code`` and
    no traceback (the trainer has already printed the line); library callers can catch it.
    Codes: 128 + the signal number for SIGTERM/SIGINT (a checkpoint was written), 1 for a
    checkpoint that cannot be written or for diverging updates (the last good one is kept).
    """

    def __init__(self, message: str, code: int):
        super().__init__(code)
        self.message = message

    def __str__(self) -> str:
        return self.message


class StopSignals:
    """``with StopSignals() as stop:`` SIGTERM and SIGINT set ``stop.signum`` instead of
    killing the process, so the loops can stop at a boundary with a checkpoint; a second
    signal acts at once through the previous handler. The previous handlers come back on
    exit. Outside the main thread (where Python cannot install handlers) nothing changes."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
            return
        signal.signal(signum, self._previous[signum])
        signal.raise_signal(signum)

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def check(self, where: str, checkpoint, save: Callable[[], object] | None) -> None:
        """At a loop boundary, after a signal: ``save()`` (``None``: ``checkpoint`` was just
        written), then raise the :class:`RunStopped` naming ``where`` and ``checkpoint``."""
        if self.signum is None:
            return
        if save is not None:
            save()
        name = signal.Signals(self.signum).name
        raise RunStopped(
            f"stopped by {name} at {where}: checkpoint {checkpoint}; resume=true continues",
            128 + self.signum,
        )
