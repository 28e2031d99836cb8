"""Teacher-forced keyframe errors of a trained keyframe policy (EquAct), per task and keyframe.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/keyframe_errors.py --run runs/equact_multi6 \
        STORE [STORE ...] [--episodes 0,1,2,3]

For every sample of each store's keyframe dataset (the observation the keyframe controller asks
on -> the expert's next keyframe, ``KeyframeDataset``), the policy's predicted keyframe against
the expert's: position error (cm), rotation error (degrees, geodesic), finger command agreement.
Printed per keyframe index j (the j-th target of its episode), median and max over episodes.
The expert's own observations are used, so the errors are the network's alone, without the
closed loop's drift. Stores of held-out seeds (``equimanip collect --seed 10000 ...`` with the
training store's options) against the training store's episodes tell fitting from
generalizing.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch

from equimanip.data import KeyframeDataset, ReplayStore
from equimanip.eval import load_for_eval
from equimanip.geometry import geodesic_angle, rotation_6d_to_matrix


def keyframe_errors(policy, store_path: str, episodes=None) -> dict[int, np.ndarray]:
    """{keyframe index j: (episodes, 3) [position error m, rotation error deg, finger ok]}."""
    store = ReplayStore.open(store_path)
    ds = KeyframeDataset(store, obs_keys=policy.config.obs_keys, episodes=episodes)
    per_episode = defaultdict(list)
    for i in range(len(ds)):
        item = ds[i]
        obs = {k: v[None] for k, v in item.items() if k.startswith("obs/")}
        obs.pop("obs/instruction_id", None)  # by text: held-out stores have their own ids
        obs["instruction"] = [item["instruction"]]
        with torch.inference_mode():
            pred = policy.predict_action(obs)[0, 0].double()
        true = item["action"][0].double()
        angle = geodesic_angle(rotation_6d_to_matrix(pred[3:9]), rotation_6d_to_matrix(true[3:9]))
        per_episode[int(item["episode"])].append(
            (
                int(item["step"]),
                (pred[:3] - true[:3]).norm().item(),
                float(np.degrees(float(angle))),
                float((pred[9] > 0) == (true[9] > 0)),
            )
        )
    by_index = defaultdict(list)
    for rows in per_episode.values():
        for j, (_, *err) in enumerate(sorted(rows)):
            by_index[j].append(err)
    return {j: np.asarray(v) for j, v in sorted(by_index.items())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("stores", nargs="+")
    ap.add_argument("--episodes", default=None, help="comma-separated episode indices")
    a = ap.parse_args()
    torch.set_num_threads(1)
    policy, _ = load_for_eval(a.run)
    episodes = [int(e) for e in a.episodes.split(",")] if a.episodes else None
    for path in a.stores:
        print(f"== {path}" + (f" episodes {a.episodes}" if episodes else ""))
        for j, v in keyframe_errors(policy, path, episodes).items():
            print(
                f"  keyframe {j}: n={len(v)}  position {np.median(v[:, 0]) * 100:.1f} cm "
                f"(max {v[:, 0].max() * 100:.1f})  rotation {np.median(v[:, 1]):.1f} deg "
                f"(max {v[:, 1].max():.1f})  finger {v[:, 2].mean():.2f}"
            )


if __name__ == "__main__":
    main()
