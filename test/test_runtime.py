"""``runtime.keep_freed_memory``: the planner's freed buffers are reused without page faults;
``runtime.StopSignals``: a signal becomes one checkpointed stop at the next boundary."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from torchrl_modip.runtime import RunStopped, StopSignals

# In a fresh process: the planner at the paper's budget (N = 512 candidates, MLP width 512: its
# activations are ~1 MiB buffers, allocated and freed by every layer) plans a few times, and
# prints the minor page faults per plan after warm-up.
SCRIPT = """
import resource, sys
import torch
from torchrl.data import Bounded
from torchrl_modip.modules import Critic, LatentWorldModel
from torchrl_modip.planners import DPGuidedMPPIPlanner
from torchrl_modip.runtime import keep_freed_memory

if sys.argv[1] == "keep" and not keep_freed_memory():
    sys.exit(print("unsupported"))
torch.manual_seed(0)
wm, critic = LatentWorldModel(17, 6, latent_dim=50, mlp_dim=512), Critic(50, 6, mlp_dim=512)
spec = Bounded(-1.0, 1.0, shape=(6,))
planner = DPGuidedMPPIPlanner(wm, critic, spec, fused=True, amp_dtype=torch.bfloat16)
obs = torch.randn(1, 17)
for _ in range(3):
    planner.plan(obs)
start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    planner.plan(obs)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start) // 3)
"""


def faults_per_plan(malloc: str) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    cmd = [sys.executable, "-c", SCRIPT, malloc]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return out.stdout.split()[-1]


def test_kept_memory_is_not_faulted_in_again():
    kept = faults_per_plan("keep")
    if kept == "unsupported":
        pytest.skip("the C library is not glibc")
    glibc = int(faults_per_plan("glibc"))
    assert glibc > 5000  # glibc returned the freed buffers: the next plan faults them in again
    assert int(kept) < glibc / 20, (kept, glibc)


def test_a_signal_stops_at_the_next_boundary_with_one_save():
    saves = []
    previous = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        stop.check("step 1", "ckpt.pt", lambda: saves.append(1))  # no signal: nothing happens
        assert saves == []
        signal.raise_signal(signal.SIGTERM)  # recorded, the process goes on
        with pytest.raises(RunStopped) as err:
            stop.check("step 2", "ckpt.pt", lambda: saves.append(2))
        assert saves == [2] and err.value.code == 128 + signal.SIGTERM
        assert "SIGTERM at step 2: checkpoint ckpt.pt" in str(err.value)
        with pytest.raises(RunStopped):  # just written by the caller: not saved again
            stop.check("step 3", "ckpt.pt", None)
        assert saves == [2]
    assert signal.getsignal(signal.SIGTERM) is previous  # the handler is put back
