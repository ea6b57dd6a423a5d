"""Planner milliseconds per plan under each process-level setting: OpenMP's wait policy (unset,
i.e. libgomp's default, PASSIVE, ACTIVE) and malloc (glibc's defaults, or freed memory kept by
``torchrl_modip.runtime.keep_freed_memory`` as the entry points do).

Both are process-wide: the wait policy is read once, when torch loads. So each measurement is a
child process running ``benchmarks/planner.py --variants ...``. The children cycle through the
settings, and the table gives the median of the children's medians.
- PASSIVE threads sleep between parallel regions. On a VM, waking a sleeping vCPU takes
  longer than the planner's small kernels, and a plan has a few hundred parallel regions (one
  per matmul and fused kernel). ACTIVE threads spin instead. That is right when the planner
  has its cores to itself, and wrong when other processes (a parallel collector, a second job)
  need them. Unset, libgomp spins for a while and then sleeps.
- glibc returns the planner's freed ~1 MiB activation buffers to the kernel, so they are
  page-faulted in again on every plan (see torchrl_modip/runtime.py).

    python benchmarks/process_settings.py [--threads 2] [--children 2] [--rounds 8]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

PLANNER = Path(__file__).with_name("planner.py")
VARIANTS = "value | fused | bf16 compiled,value | fused | fp32 compiled"
POLICIES = ("unset", "PASSIVE", "ACTIVE")
MALLOCS = ("glibc", "keep")


def run_child(policy: str, malloc: str, args) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ms.json"
        cmd = [sys.executable, str(PLANNER), "--threads", str(args.threads)]
        cmd += ["--rounds", str(args.rounds), "--variants", args.variants, "--json", str(out)]
        cmd += ["--malloc", malloc]
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        if policy == "unset":
            env["BENCH_OMP_WAIT_POLICY_UNSET"] = "1"  # planner.py would default to PASSIVE
        else:
            env["OMP_WAIT_POLICY"] = policy
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--children", type=int, default=2, help="child processes per setting")
    parser.add_argument("--rounds", type=int, default=8, help="plans per variant per child")
    parser.add_argument("--variants", default=VARIANTS)
    args = parser.parse_args()
    settings = list(itertools.product(POLICIES, MALLOCS))
    medians = {setting: {} for setting in settings}  # setting -> variant -> per-child medians
    for child in range(args.children):
        for policy, malloc in settings:
            print(f"child {child + 1}/{args.children}: {policy}, malloc {malloc} ...", flush=True)
            for name, ms in run_child(policy, malloc, args).items():
                medians[(policy, malloc)].setdefault(name, []).append(ms)
    print(
        f"\nthreads: {args.threads}; ms per plan, median over {args.children} child processes "
        f"per setting (each child's value is its own median of {args.rounds} plans)"
    )
    header = f"{'variant':32s} {'malloc':7s}" + "".join(f"{p:>9s}" for p in POLICIES)
    print(header + "\n" + "-" * len(header))
    for name in medians[settings[0]]:
        for malloc in MALLOCS:
            row = "".join(f"{statistics.median(medians[(p, malloc)][name]):9.1f}" for p in POLICIES)
            print(f"{name:32s} {malloc:7s}{row}")


if __name__ == "__main__":
    main()
