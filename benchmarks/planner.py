"""Milliseconds per plan of the DP-guided MPPI planner at the paper's budget, against its floor.

Budget (paper Table 6, HalfCheetah sizes): N = 512 candidates, I = 6 iterations, H = 4, K = 64
elites, N_pi = 24 diffusion-policy proposals with 5 denoising steps and chunk 4, latent 50, MLP
width 512, observation 17, action 6. The networks are the library's own (LatentWorldModel,
Critic, DiffusionChunkPolicy) with the zero-initialised output layers re-drawn so that returns
are not all equal. Rows:

- ``value`` / ``q`` terminal (paper Table 3 measures Q(z, pi(z)) at 2.90x the cost of V(z));
- the levers: plain protocol loop (``fused=False``) vs the fused evaluator, float32 vs bfloat16,
  eager vs ``torch.compile``;
- TorchRL's ``MPPIPlanner`` doing the same rollouts (same networks, V(z_H) terminal, Gaussian
  candidates only) through a ``ModelBasedEnvBase``, and our planner without prior for a like-for-
  like ratio;
- the floor: the plan's matmul FLOPs (counted with ``FlopCounterMode``) divided by the matmul
  throughput measured here for float32 and bfloat16.

Variants run in rounds, one plan each, back to back, so they share the machine's load; the table
gives medians after warm-up. A precision check plans the same states in float32 and bfloat16 and
scores both plans with the float32 model: the bfloat16 gap is compared with float32's own
seed-to-seed spread.

    python benchmarks/planner.py [--threads 2] [--rounds 15] [--no-compile] [--variants A,B]

The OpenMP wait policy is read once, when torch loads: ``OMP_WAIT_POLICY`` from the environment
(PASSIVE when unset). ``benchmarks/process_settings.py`` compares policies and malloc settings
in child processes.

The "faults" column is the median number of minor page faults per plan: with glibc's defaults
(``--malloc glibc``) the planner's freed activation buffers go back to the kernel and are
faulted in again (see torchrl_modip/runtime.py).

The "CPU ms" column is the process CPU time per plan (all threads): on a shared machine it
shows how much of the wall time was spent computing rather than waiting for a core.
"""
# ruff: noqa: E402  (OMP_WAIT_POLICY must be set before torch is imported)

from __future__ import annotations

import os

if not os.environ.pop("BENCH_OMP_WAIT_POLICY_UNSET", ""):  # set by process_settings.py
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import resource
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torch.utils.flop_counter import FlopCounterMode
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules.planners import MPPIPlanner

from torchrl_modip.modules import Critic, DiffusionChunkPolicy, LatentWorldModel
from torchrl_modip.planners import DPGuidedMPPIPlanner
from torchrl_modip.runtime import keep_freed_memory

OBS, ACT, LATENT, WIDTH, GAMMA = 17, 6, 50, 512, 0.99
LOAD_BEFORE = os.getloadavg()
BUDGET = dict(horizon=4, num_samples=512, num_prior_samples=24, num_elites=64, iterations=6)
TORCHRL = "TorchRL MPPIPlanner (no prior) | env rollout | fp32 eager"
HEADLINE = "value | fused | bf16 compiled"


def make_networks():
    torch.manual_seed(0)
    world_model = LatentWorldModel(OBS, ACT, latent_dim=LATENT, mlp_dim=WIDTH)
    critic = Critic(LATENT, ACT, mlp_dim=WIDTH)
    prior = DiffusionChunkPolicy(LATENT, ACT, chunk=4, denoising_steps=5)
    for head in [world_model.reward_head, *critic.v_nets, critic.q_net]:
        head[-1].reset_parameters()  # zero-initialised in training; random here
    return world_model.eval(), critic.eval(), prior.eval()


class _LatentStep(nn.Module):
    def __init__(self, world_model):
        super().__init__()
        self.world_model = world_model

    def forward(self, latent, action):
        return self.world_model.next_and_reward(latent, action)


class LatentEnv(ModelBasedEnvBase):
    """The world model as a TorchRL model-based env over the latent state."""

    def __init__(self, world_model):
        module = TensorDictModule(
            _LatentStep(world_model), in_keys=["latent", "action"], out_keys=["latent", "reward"]
        )
        super().__init__(module)
        self.observation_spec = Composite(latent=Unbounded((LATENT,)))
        self.state_spec = Composite(latent=Unbounded((LATENT,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACT,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict, **kwargs):
        raise NotImplementedError("planning starts from a given latent")


class DiscountedReturn(TensorDictModuleBase):
    """Eq. (6) as TorchRL's planner expects it: an ``"advantage"`` whose first step is the score."""

    in_keys = [("next", "reward"), ("next", "latent")]
    out_keys = ["advantage"]

    def __init__(self, critic, horizon):
        super().__init__()
        self.critic = critic
        self.register_buffer("discounts", GAMMA ** torch.arange(horizon, dtype=torch.float32))
        self.horizon = horizon

    def forward(self, td):
        reward = td.get(("next", "reward"))  # [..., H, 1]
        terminal = self.critic.value(td.get(("next", "latent"))[..., -1, :])  # [..., 1]
        score = (reward.squeeze(-1) * self.discounts).sum(-1, keepdim=True)
        score = score + GAMMA**self.horizon * terminal
        td.set("advantage", score.unsqueeze(-2).expand(*reward.shape))
        return td


def make_variants(world_model, critic, prior, compile_: bool) -> dict:
    """name -> planner (or TorchRL's); names read "terminal | evaluator | precision mode"."""
    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    bf16 = torch.bfloat16

    def ours(**kwargs):
        return DPGuidedMPPIPlanner(
            world_model, critic, spec, **{"prior": prior, **BUDGET, **kwargs}
        )

    torchrl_planner = MPPIPlanner(
        LatentEnv(world_model),
        DiscountedReturn(critic, BUDGET["horizon"]),
        temperature=0.01,
        planning_horizon=BUDGET["horizon"],
        optim_steps=BUDGET["iterations"],
        num_candidates=BUDGET["num_samples"],
        top_k=BUDGET["num_elites"],
    )

    variants = {
        "value | protocol loop | fp32 eager": ours(fused=False),
        "value | fused | fp32 eager": ours(fused=True),
        "value | protocol loop | bf16 autocast eager": ours(fused=False, amp_dtype=bf16),
        "value | fused | bf16 eager": ours(fused=True, amp_dtype=bf16),
        "q | protocol loop | fp32 eager": ours(terminal="q", fused=False),
        "no prior | protocol loop | fp32 eager": ours(prior=None, fused=False),
        TORCHRL: torchrl_planner,
    }
    if compile_:
        variants |= {
            "value | protocol loop | fp32 compiled": ours(compile=True, fused=False),
            "value | fused | fp32 compiled": ours(compile=True),
            HEADLINE: ours(compile=True, amp_dtype=bf16),
            "q | fused | bf16 compiled": ours(terminal="q", compile=True, amp_dtype=bf16),
            "no prior | fused | bf16 compiled": ours(prior=None, compile=True, amp_dtype=bf16),
        }
    return variants


def minflt() -> int:
    """Minor page faults of this process so far."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def plan_once(planner, world_model, obs):
    if isinstance(planner, DPGuidedMPPIPlanner):
        return planner.plan(obs)
    with torch.no_grad():  # TorchRL's planner plans from the latent state
        latent = world_model.encode(obs)
        return planner(TensorDict({"latent": latent}, latent.shape[:1]))


def matmul_gflops(dtype: torch.dtype, rounds: int = 30) -> float:
    """Throughput of the plan's dominant matmul shape: [2, 512, 512] x [2, 512, 512]."""
    a = torch.randn(2, 512, WIDTH, dtype=dtype)
    b = torch.randn(2, WIDTH, WIDTH, dtype=dtype)
    times = []
    for i in range(rounds + 5):
        start = time.perf_counter()
        torch.bmm(a, b)
        if i >= 5:
            times.append(time.perf_counter() - start)
    return 2 * a.numel() * WIDTH / statistics.median(times) / 1e9


def plan_flops(plan, obs) -> int:
    with FlopCounterMode(display=False) as counter:
        plan(obs)
    return counter.get_total_flops()


def precision_check(world_model, candidate, states: int = 16, seeds: int = 3) -> dict:
    """Plan the same states with the float32 reference and ``candidate``; score both plans with
    the float32 model (Eq. (6)), and compare the gap with float32's own seed-to-seed spread."""
    spec = Bounded(-1.0, 1.0, shape=(ACT,))
    reference = DPGuidedMPPIPlanner(
        world_model, candidate.critic, spec, prior=candidate.prior, fused=False, **BUDGET
    )
    obs = torch.randn(states, OBS, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        z = world_model.encode(obs)

    def scores(planner):  # [seeds, states]
        runs = []
        for seed in range(seeds):
            torch.manual_seed(seed)
            plan = planner.plan(obs)[1]
            with torch.no_grad():
                runs.append(reference.score_latents(z, plan.transpose(0, 1).contiguous()))
        return torch.stack(runs)

    fp32, other = scores(reference), scores(candidate)
    with torch.no_grad():
        random_plans = torch.rand(BUDGET["horizon"], states, ACT, generator=torch.Generator())
        random_score = reference.score_latents(z, random_plans * 2 - 1)
    return {
        "planned return, fp32 reference": fp32.mean().item(),
        "planned return, candidate": other.mean().item(),
        "return of a random sequence": random_score.mean().item(),
        "|fp32 - fp32| across seeds": (fp32[0] - fp32[1]).abs().mean().item(),
        "|candidate - fp32| same seed": (other - fp32).abs().mean().item(),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--no-compile", action="store_true")
    parser.add_argument(
        "--variants",
        help="comma-separated names (or parts of names) of the rows to run; "
        "the precision check is skipped",
    )
    parser.add_argument("--json", help="also write {variant: median ms} to this file")
    parser.add_argument(
        "--malloc",
        choices=("keep", "glibc"),
        default="keep",
        help="keep: torchrl_modip.runtime.keep_freed_memory(), as the entry points do; "
        "glibc: the C library's defaults",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    kept = args.malloc == "keep" and keep_freed_memory()
    world_model, critic, prior = make_networks()
    variants = make_variants(world_model, critic, prior, not args.no_compile)
    if args.variants:
        wanted = args.variants.split(",")
        variants = {k: v for k, v in variants.items() if any(w.strip() in k for w in wanted)}
        if not variants:
            parser.error(f"--variants {args.variants!r} matches none of the variant names")
    obs, spec = torch.randn(1, OBS), Bounded(-1.0, 1.0, shape=(ACT,))
    for planner in variants.values():  # warm-up (and compilation)
        for _ in range(args.warmup):
            plan_once(planner, world_model, obs)
    wall, cpu, faults = ({name: [] for name in variants} for _ in range(3))
    for _ in range(args.rounds):
        for name, planner in variants.items():
            start, start_cpu, start_faults = time.perf_counter(), time.process_time(), minflt()
            plan_once(planner, world_model, obs)
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
            faults[name].append(minflt() - start_faults)
    ms = {name: 1e3 * statistics.median(t) for name, t in wall.items()}
    cpu_ms = {name: 1e3 * statistics.median(t) for name, t in cpu.items()}
    faults_per_plan = {name: statistics.median(f) for name, f in faults.items()}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(ms, f, indent=1)
    flops, q_flops = (
        plan_flops(DPGuidedMPPIPlanner(world_model, critic, spec, prior=prior, **kw).plan, obs)
        for kw in (BUDGET, {**BUDGET, "terminal": "q"})
    )
    gflops = {dt: matmul_gflops(dt) for dt in (torch.float32, torch.bfloat16)}
    floor = {dt: flops / g / 1e6 for dt, g in gflops.items()}

    with open("/proc/cpuinfo") as f:
        cpu_name = next((ln.split(":", 1)[1].strip() for ln in f if "model name" in ln), "?")
    print(
        f"CPU: {cpu_name} ({os.cpu_count()} logical CPUs); torch {torch.__version__}; "
        f"threads: {args.threads}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}; "
        f"load average before/after: {LOAD_BEFORE} / {os.getloadavg()}; malloc: "
        f"{'freed memory kept (keep_freed_memory)' if kept else 'glibc defaults'}"
    )
    print(f"budget: {BUDGET}, latent {LATENT}, width {WIDTH}, DP 5 denoising steps, chunk 4")
    print(
        f"matmul FLOPs per plan: value terminal {flops / 1e9:.1f} G, q terminal "
        f"{q_flops / 1e9:.1f} G; measured matmul throughput: fp32 "
        f"{gflops[torch.float32]:.0f} GFLOP/s, bf16 {gflops[torch.bfloat16]:.0f} GFLOP/s"
    )
    print(
        f"floor = FLOPs / throughput: fp32 {floor[torch.float32]:.1f} ms, "
        f"bf16 {floor[torch.bfloat16]:.1f} ms\n"
    )
    header = (
        f"{'variant':58s} {'ms/plan':>8s} {'CPU ms':>7s} {'faults':>7s} {'TorchRL/this':>12s} "
        f"{'x floor':>8s}"
    )
    print(header + "\n" + "-" * len(header))
    for name, value in ms.items():
        own_floor = floor[torch.bfloat16 if "bf16" in name else torch.float32]
        speedup = f"{ms[TORCHRL] / value:11.1f}x" if TORCHRL in ms else f"{'-':>12s}"
        print(
            f"{name:58s} {value:8.1f} {cpu_ms[name]:7.1f} {faults_per_plan[name]:7.0f} {speedup} "
            f"{value / own_floor:7.1f}x"
        )
    print("(x floor: against the fp32 floor for fp32 rows, the bf16 floor for bf16 rows)")
    for q, v in (
        ("q | protocol loop | fp32 eager", "value | protocol loop | fp32 eager"),
        ("q | fused | bf16 compiled", HEADLINE),
    ):
        if q in ms:
            print(
                f"q / value terminal, {v.split(' | ', 1)[1]}: {ms[q] / ms[v]:.2f}x "
                "(paper Table 3: 85.75 / 29.54 s = 2.90x)"
            )
    if args.variants:
        return
    candidate = variants.get(HEADLINE, variants["value | fused | bf16 eager"])
    print(
        f"\nprecision check, {HEADLINE if HEADLINE in variants else 'bf16 eager'} vs the fp32 "
        "protocol loop (both plans scored with the fp32 model, 16 states x 3 seeds):"
    )
    for name, value in precision_check(world_model, candidate).items():
        print(f"  {name:40s} {value:9.4f}")


if __name__ == "__main__":
    main()
