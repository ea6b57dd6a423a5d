"""Planner milliseconds per plan under OpenMP's wait policies: unset (libgomp's default), PASSIVE
and ACTIVE.

The policy is read once, when torch loads, so each measurement is a child process running
``benchmarks/planner.py --variants ...``; the children alternate between the policies, and the
table gives the median over all their rounds. PASSIVE threads sleep between parallel regions;
on a VM waking a sleeping vCPU takes far longer than the planner's small kernels, and a plan
has a few hundred parallel regions (one per matmul and fused kernel). ACTIVE threads spin
instead: the right choice when the planner has its cores to itself, the wrong one when other
processes (a parallel collector, a second job) need them. Unset, libgomp spins for a while and
then sleeps.

    python benchmarks/omp_wait_policy.py [--threads 2] [--children 3] [--rounds 8]
"""

from __future__ import annotations

import argparse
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


def run_child(policy: str, threads: int, rounds: int, variants: str) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ms.json"
        cmd = [sys.executable, str(PLANNER), "--threads", str(threads), "--rounds", str(rounds)]
        cmd += ["--variants", variants, "--json", str(out)]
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
    parser.add_argument("--children", type=int, default=3, help="child processes per policy")
    parser.add_argument("--rounds", type=int, default=8, help="plans per variant per child")
    parser.add_argument("--variants", default=VARIANTS)
    args = parser.parse_args()
    medians = {policy: {} for policy in POLICIES}  # policy -> variant -> per-child medians
    for child in range(args.children):
        for policy in POLICIES:
            print(f"child {child + 1}/{args.children}, {policy} ...", flush=True)
            for name, ms in run_child(policy, args.threads, args.rounds, args.variants).items():
                medians[policy].setdefault(name, []).append(ms)
    print(
        f"\nthreads: {args.threads}; median over {args.children} children per policy "
        f"(ms per plan; each child's value is its own median of {args.rounds} plans)"
    )
    header = f"{'variant':32s}" + "".join(f"{p:>9s}" for p in POLICIES) + "  PASSIVE/ACTIVE"
    print(header + "\n" + "-" * len(header))
    for name in medians["PASSIVE"]:
        ms = {p: statistics.median(medians[p][name]) for p in POLICIES}
        row = "".join(f"{ms[p]:9.1f}" for p in POLICIES)
        print(f"{name:32s}{row} {ms['PASSIVE'] / ms['ACTIVE']:14.2f}x")


if __name__ == "__main__":
    main()
