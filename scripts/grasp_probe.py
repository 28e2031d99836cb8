"""Where does a policy grasp? pick_place: regress the grasp on the block; open_drawer: where it
closed on the handle, per failed episode.

    .venv/bin/python scripts/grasp_probe.py RUN [--seeds 10000:10030] [--setting canonical]
    .venv/bin/python scripts/grasp_probe.py RUN --drawer [--failed 14]

pick_place, per seed: roll the policy out until it first commands the fingers closed (at most 60
steps) and record the gripper's xy when it first came within 2 cm of the block's centre height
(or at the close, if it never did). Prints, per axis, the least-squares fit ``grasp = slope *
block + offset`` (slope 1: the grasp follows the block; 0: the policy ignores it and replays an
average demo) and the grasp's xy distance from the block.

``--drawer`` (an open_drawer run, after ``equimanip eval``): for the first ``--failed`` failed
episodes of its results.json, the gripper's offset from the handle centre (drawer frame, cm:
x out of the cabinet, y along the handle, z up) at its first finger close, and how far the
drawer opened. Numbers in docs/equibot.md come from this.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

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


def drawer_failures(run: str, count: int, setting: str = "canonical") -> list[dict]:
    """Roll out the first ``count`` failed seeds of the run's open_drawer evaluation again."""
    results = Path(run) / "eval" / "open_drawer" / "results.json"
    if not results.is_file():
        raise SystemExit(f"{results} not found: run `equimanip eval --run {run}` first")
    episodes = json.loads(results.read_text())["settings"][setting]["results"]
    seeds = [e["seed"] for e in episodes if not e["success"]][:count]
    policy, info = load_for_eval(run)
    rows = []
    for seed in seeds:
        env = make("open_drawer", setting, seed=seed, **env_kwargs_for(policy, info))
        ctrl = controller_for(policy, seed)
        obs, _ = env.reset(seed=seed)
        ctrl.reset()
        opened, close = 0.0, None
        for _ in range(env.task.max_steps):
            action = ctrl.act(obs)
            obs, *_ = env.step(action)
            opened = max(opened, env.joint_pos("drawer"))
            if close is None and action[9] > 0:
                pos, rot = env.body_pose("drawer")  # canonical frame, as is grip below
                grip = env.transform.inv_point(np.asarray(obs["agent_pos"][:3], np.float64))
                close = (grip - pos) @ rot - np.asarray(env.task.HANDLE)
        rows.append({"seed": seed, "close_offset_m": close, "opened_m": opened})
        env.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("--seeds", default="10000:10030", help="first:last (exclusive)")
    ap.add_argument("--setting", default="canonical")
    ap.add_argument("--drawer", action="store_true", help="open_drawer: the failed episodes")
    ap.add_argument("--failed", type=int, default=14, help="--drawer: how many failures")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.drawer:
        for r in drawer_failures(a.run, a.failed, a.setting):
            off = "never closed"
            if r["close_offset_m"] is not None:
                x, y, z = 100 * r["close_offset_m"]
                off = f"closed at x {x:+.1f} y {y:+.1f} z {z:+.1f} cm"
            print(f"seed {r['seed']}: {off}; opened {100 * r['opened_m']:.1f} cm")
        return
    lo, hi = (int(x) for x in a.seeds.split(":"))
    r = probe(a.run, range(lo, hi), a.setting)
    for axis in "xy":
        print(f"{axis}: grasp = {r[f'slope_{axis}']:.2f} * block + {r[f'offset_{axis}']:.3f}")
    print(
        f"grasp xy error: mean {100 * r['error_mean_m']:.1f} cm, median "
        f"{100 * r['error_median_m']:.1f} cm over {int(r['episodes'])} episodes"
    )


if __name__ == "__main__":
    main()
