"""Scripted demonstrations for robosuite ``Lift``, recorded in Robomimic's hdf5 layout.

    python -m torchrl_modip.data.scripted_lift out=<path.hdf5> demos=<n> [seed=0] [noise=1] \\
        [successful_only=false]

Why: Robomimic's proficient-human Lift data cannot be downloaded here, and a random policy never
lifts the cube, so the ``lift`` task needs demonstrations of its own. ``ScriptedLiftPolicy`` is an
OSC_POSE waypoint script (above the cube, descend, close the gripper, lift) that reads only the
task's flat observation (``envs.obs_layout("lift")``), the vector a learned policy sees: the
demos are then a function of what BC can condition on. Per-episode noise on the waypoints and
Gaussian noise on the arm actions make the demos differ.

The file follows Robomimic's layout (``data/demo_<i>/{obs,next_obs}/<key>``, ``actions``,
``rewards``, ``dones``, ``states``; ``data.attrs["env_args"]`` and ``"total"``, each demo's
``num_samples`` and ``model_file``), so ``data.load_robomimic_hdf5`` and the ``lift`` task config
(``task.dataset=<path>``) read it as they read Robomimic's own. Rewards and ``dones`` are the
success flag; the episode ends at success, as the task's env does. Episode ``i`` (counting
attempts) is reset with seed ``seed + i`` and draws its noise from ``default_rng([seed, i])``.
``successful_only=true`` keeps only successful episodes (as Robomimic's ``ph`` data are) and
tries until ``demos`` of them are recorded. Prints one JSON line: demos, attempts, success rate.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np
import torch
from scipy.spatial.transform import Rotation
from tensordict import TensorDictBase
from tqdm import tqdm

from torchrl_modip.cli import boolean, parse_key_values, positive_int, run_main
from torchrl_modip.data.loaders import dataset_fingerprint, load_robomimic_hdf5
from torchrl_modip.envs import make_gym_env, obs_layout

USAGE = (
    "usage: python -m torchrl_modip.data.scripted_lift out=<path.hdf5> demos=<n> [seed=0] "
    "[noise=1] [successful_only=false]"
)


def _slices() -> dict[str, slice]:
    """Where each Robomimic low_dim key sits in the flat observation."""
    out, start = {}, 0
    for key, size in obs_layout("lift"):
        out[key] = slice(start, start + size)
        start += size
    return out


SLICES = _slices()
# robosuite's "object-state" for Lift starts with cube_pos (3) then cube_quat (4, xyzw).
_CUBE_POS = slice(SLICES["object"].start, SLICES["object"].start + 3)
_CUBE_QUAT = slice(_CUBE_POS.stop, _CUBE_POS.stop + 4)

_POS_GAIN = 20.0  # action per metre of position error: 5 cm -> full speed (~1 cm per step)
_ROT_GAIN = 4.0  # action per radian of orientation error (full scale = 0.5 rad per step)
_XY_TOL, _Z_TOL, _YAW_TOL = 0.01, 0.01, 0.1  # m, m, rad: close enough to descend / to grasp
# Gripper opening (sum of the two finger joints): 0.08 open; the cube is 4.0-4.4 cm wide.
_CLOSING, _HELD = 0.07, (0.035, 0.047)
_OPEN, _CLOSE = -1.0, 1.0
_DOWN = Rotation.from_euler("x", np.pi)  # gripper pointing down, fingers along the world axes


def _yaw(rotation: Rotation) -> float:
    x_axis = rotation.apply([1.0, 0.0, 0.0])
    return float(np.arctan2(x_axis[1], x_axis[0]))


def _yaw_error(gripper_yaw: float, cube: Rotation) -> float:
    """Smallest yaw turn (in [-pi/4, pi/4)) that lines the fingers up with a pair of faces of
    the cube, which looks the same every 90 degrees."""
    return (_yaw(cube) - gripper_yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4


class ScriptedLiftPolicy:
    """OSC_POSE waypoint demonstrator for ``Lift``: observation -> action in [-1, 1].

    The phase is read off the observation, not kept as a counter, so the action is a function of
    the observation (and of this episode's waypoint offsets): hold the cube and rise when the
    gripper is closed around it; close when the gripper is at the grasp point; descend when it
    is above it with the fingers turned to the cube's faces; else go to the hover point above
    the cube. Arm actions are proportional to the position error and to the rotation error
    towards "pointing down, yaw matched to the cube modulo 90 degrees" (a diagonal grasp jams
    the fingers on the cube's corners).

    ``noise`` scales both noises: per-episode waypoint offsets (grasp point ~N(0, 4 mm) per
    axis, hover height 8 +- 3 cm, speed +-20 %) and N(0, 0.1) on the six arm actions; ``noise=0``
    is deterministic. Call :meth:`reset` at the start of each episode. Measured: 100 of 100
    episodes lifted at ``noise=1`` (25-45 steps), 50 of 50 at ``noise=2`` (30-157 steps).
    """

    def __init__(self, noise: float = 1.0, seed: int | Sequence[int] | None = None):
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Draw this episode's waypoint offsets."""
        n, rng = self.noise, self.rng
        self.grasp_offset = np.clip(rng.normal(0.0, 0.004 * n, 3), -0.008, 0.008)
        self.hover = 0.08 + rng.uniform(-0.03, 0.03) * n
        self.gain = _POS_GAIN * (1.0 + rng.uniform(-0.2, 0.2) * n)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action (float64 ``[7]``: position, rotation, gripper) for one flat observation."""
        cube, eef = obs[_CUBE_POS], obs[SLICES["robot0_eef_pos"]]
        fingers = obs[SLICES["robot0_gripper_qpos"]]
        width = float(fingers[0] - fingers[1])
        current = Rotation.from_quat(obs[SLICES["robot0_eef_quat"]])
        yaw = _yaw(current)
        yaw_error = _yaw_error(yaw, Rotation.from_quat(obs[_CUBE_QUAT]))
        grasp = cube + self.grasp_offset
        xy_error = float(np.linalg.norm(grasp[:2] - eef[:2]))
        height = float(eef[2] - grasp[2])

        gripper = _OPEN
        if _HELD[0] < width < _HELD[1] and np.linalg.norm(eef - cube) < 2 * _XY_TOL:
            goal, gripper = np.array([grasp[0], grasp[1], eef[2] + 0.05]), _CLOSE  # lift
        elif (xy_error < _XY_TOL and height < _Z_TOL) or (
            width < _CLOSING and xy_error < 2 * _XY_TOL and height < 2 * _Z_TOL
        ):
            goal, gripper = grasp, _CLOSE  # close; once closing, a looser tolerance holds it
        elif xy_error < 2 * _XY_TOL and abs(yaw_error) < _YAW_TOL:
            goal = grasp  # descend
        else:
            goal = grasp + np.array([0.0, 0.0, self.hover])  # above the cube
        target = Rotation.from_euler("z", yaw + yaw_error) * _DOWN
        action = np.empty(7)
        action[:3] = (goal - eef) * self.gain
        action[3:6] = (target * current.inv()).as_rotvec() * _ROT_GAIN
        action[:6] += self.rng.normal(0.0, 0.1 * self.noise, 6)
        action[6] = gripper
        return np.clip(action, -1.0, 1.0)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        """TorchRL policy interface (``make_env("lift")``): reads ``"observation"``, writes
        ``"action"``."""
        obs = td["observation"].detach().cpu().numpy().astype(np.float64)
        return td.set("action", torch.as_tensor(self.act(obs), dtype=torch.float32))


def run_episode(env, policy: ScriptedLiftPolicy, seed: int) -> dict[str, np.ndarray]:
    """One episode on the gymnasium env of ``make_gym_env("lift")``: per-step ``obs``,
    ``next_obs``, ``actions``, ``rewards``, ``dones`` (success) and ``states`` (MuJoCo state
    before each step, what Robomimic stores to replay a demo). ``policy`` is fresh or reset."""
    obs, _ = env.reset(seed=seed)
    sim = env.unwrapped.env.sim
    steps: dict[str, list] = {k: [] for k in ("obs", "next_obs", "actions", "rewards", "states")}
    done = truncated = False
    while not (done or truncated):
        steps["states"].append(sim.get_state().flatten())
        action = policy.act(obs)
        next_obs, reward, done, truncated, _ = env.step(action)
        for key, value in (("obs", obs), ("next_obs", next_obs), ("actions", action)):
            steps[key].append(value)
        steps["rewards"].append(reward)
        obs = next_obs
    episode = {key: np.asarray(value) for key, value in steps.items()}
    episode["dones"] = episode["rewards"].astype(np.int64)
    return episode


def env_args(env) -> dict:
    """Robomimic's ``env_args`` (``EnvRobosuite.serialize()``), read off the robosuite env."""
    import robosuite

    raw = env.unwrapped.env
    kwargs = {
        "robots": [robot.name for robot in raw.robots],
        "controller_configs": raw.robots[0].composite_controller_config,
        "has_renderer": raw.has_renderer,
        "has_offscreen_renderer": raw.has_offscreen_renderer,
        "use_camera_obs": raw.use_camera_obs,
        "use_object_obs": raw.use_object_obs,
        "reward_shaping": raw.reward_shaping,
        "reward_scale": raw.reward_scale,
        "control_freq": raw.control_freq,
        "horizon": raw.horizon,
        "ignore_done": raw.ignore_done,
    }
    return {
        "env_name": type(raw).__name__,
        "env_version": robosuite.__version__,
        "type": 1,  # robomimic EnvType.ROBOSUITE_TYPE
        "env_kwargs": kwargs,
    }


def _write_demo(group: h5py.Group, episode: dict[str, np.ndarray], model_file: str) -> None:
    for part in ("obs", "next_obs"):
        for key, where in SLICES.items():
            group.create_dataset(f"{part}/{key}", data=episode[part][:, where])
    for key in ("actions", "rewards", "dones", "states"):
        group.create_dataset(key, data=episode[key])
    group.attrs["num_samples"] = len(episode["actions"])
    group.attrs["model_file"] = model_file


def record(
    out: str | os.PathLike,
    demos: int,
    *,
    seed: int = 0,
    noise: float = 1.0,
    successful_only: bool = False,
    progress: bool = True,
) -> dict:
    """Record ``demos`` episodes of ``ScriptedLiftPolicy`` into ``out`` (written to a temporary
    file beside it, then moved into place, so ``out`` is never half-written). Returns the
    summary that the entry point prints."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    env = make_gym_env("lift")
    max_attempts = 10 * demos if successful_only else demos
    kept = successes = attempts = total = 0
    try:
        with (
            h5py.File(tmp, "w") as file,
            tqdm(total=demos, desc="scripted lift", unit="demo", disable=not progress) as bar,
        ):
            data = file.create_group("data")
            while kept < demos and attempts < max_attempts:
                policy = ScriptedLiftPolicy(noise, seed=[seed, attempts])
                episode = run_episode(env, policy, seed + attempts)
                attempts += 1
                success = bool(episode["dones"][-1])
                successes += success
                bar.set_postfix(success=f"{successes}/{attempts}", refresh=False)
                if success or not successful_only:
                    model_file = env.unwrapped.env.sim.model.get_xml()
                    _write_demo(data.create_group(f"demo_{kept}"), episode, model_file)
                    kept += 1
                    total += len(episode["actions"])
                    bar.update()
            if kept < demos:
                raise RuntimeError(
                    f"only {kept} successful demos in {attempts} attempts (noise={noise}); "
                    "lower noise or set successful_only=false"
                )
            data.attrs["env_args"] = json.dumps(env_args(env))
            data.attrs["total"] = total
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
        env.close()
    return {
        "out": str(out),
        "demos": kept,
        "samples": total,
        "attempts": attempts,
        "success_rate": successes / attempts,
        "fingerprint": dataset_fingerprint(load_robomimic_hdf5(out)),  # what results will name
    }


def _non_negative(value: str) -> float:
    number = float(value)
    if not number >= 0.0:  # also refuses nan
        raise ValueError(f"expected a number >= 0, got {value!r}")
    return number


def _hdf5_path(value: str) -> str:
    if not value.endswith((".hdf5", ".h5")) or Path(value).is_dir():
        raise ValueError(f"expected a file path ending in .hdf5, got {value!r}")
    return value


_ARGS = {
    "out": _hdf5_path,
    "demos": positive_int,
    "seed": int,
    "noise": _non_negative,
    "successful_only": boolean,
}


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(
        "scripted_lift",
        argv,
        usage=USAGE,
        doc=__doc__,
        parse=lambda args: parse_key_values(args, _ARGS, ("out", "demos")),
        run=lambda kwargs: record(**kwargs),
        errors=(ValueError, RuntimeError, OSError),
    )


if __name__ == "__main__":
    sys.exit(main())
