"""Does a pick_place policy find the block? Regress where it grasps on where the block is.

    .venv/bin/python scripts/grasp_probe.py RUN [--seeds 10000:10030] [--setting canonical]

Per seed: roll the policy out until it first commands the fingers closed (at most 60 steps) and
record the gripper's xy when it first came within 2 cm of the block's centre height (or at the
close, if it never did). Prints, per axis, the least-squares fit ``grasp = slope * block +
offset`` (slope 1: the grasp follows the block; 0: the policy ignores it and replays an average
demo) and the grasp's xy distance from the block. Numbers in docs/equibot.md come from this.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from equimanip.envs import make
from equimanip.eval import controller_for, env_kwargs_for, load_for_eval


def probe(run: str, seeds: range, setting: str = "canonical") -> dict[str, float]:
    policy, info = load_for_eval(run)
    block, grasp = [], []
    for seed in seeds:
        env = make("pick_place", setting, seed=seed, **env_kwargs_for(policy, info))
        ctrl = controller_for(policy, seed)
        obs, _ = env.reset(seed=seed)
        ctrl.reset()
        centre, _ = env.body_pose("target")
        low = None
        for _ in range(60):
            action = ctrl.act(obs)
            grip = np.asarray(obs["agent_pos"][:3], dtype=np.float64)
            if low is None and grip[2] < centre[2] + 0.02:
                low = grip
            if action[9] > 0:
                break
            obs, *_ = env.step(action)
        block.append(centre[:2])
        grasp.append((low if low is not None else grip)[:2])
        env.close()
    b, g = np.asarray(block), np.asarray(grasp)
    out = {"episodes": float(len(b))}
    for i, axis in enumerate("xy"):
        slope, offset = np.linalg.lstsq(np.c_[b[:, i], np.ones(len(b))], g[:, i], rcond=None)[0]
        out[f"slope_{axis}"], out[f"offset_{axis}"] = float(slope), float(offset)
    err = np.linalg.norm(g - b, axis=1)
    out["error_mean_m"], out["error_median_m"] = float(err.mean()), float(np.median(err))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--seeds", default="10000:10030", help="first:last (exclusive)")
    ap.add_argument("--setting", default="canonical")
    a = ap.parse_args()
    lo, hi = (int(x) for x in a.seeds.split(":"))
    torch.set_num_threads(1)
    r = probe(a.run, range(lo, hi), a.setting)
    for axis in "xy":
        print(f"{axis}: grasp = {r[f'slope_{axis}']:.2f} * block + {r[f'offset_{axis}']:.3f}")
    print(
        f"grasp xy error: mean {100 * r['error_mean_m']:.1f} cm, median "
        f"{100 * r['error_median_m']:.1f} cm over {int(r['episodes'])} episodes"
    )


if __name__ == "__main__":
    main()
