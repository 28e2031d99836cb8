"""Old vs new GraphAttentionBlock / SO2Convolution on CPU, in one process, at the policies' sizes.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/bench_so2.py [--family e3flow|equact|all]
        [--repeats 9] [--clock thread|wall] [--policy] [--profile equact.stem]

"old" is the frozen copy of the layers as they were on 2026-12-22 (tests/nn/_so2_reference.py,
`v2_attention` / `v2_so2_conv`: the block in each edge's frame, autograd through the per-m
blocks; the copy from before the first CPU speed-up, `reference_attention`, stays there for the
parity tests), run on the same modules' parameters; "new" is the layer itself. Each size times
old and new alternately (forward under no_grad, then forward + backward
of a random projection of the output), one torch thread, and prints the median of `--repeats`
rounds and the ratio old / new. The default clock is this thread's CPU time, which a machine
loaded by other processes disturbs less than wall time. Every size first checks that old and
new agree (largest difference relative to the largest entry, forward and input gradients).

Sizes: the blocks of the "cpu" presets, `equimanip.policies.e3flow.config` (batch 32, 256
points -> 32 -> 8 samples -> the gripper node; lmax 2, mmax 2, heads 4, k 8, 16 radial
functions) and `equimanip.policies.equact.config` (batch 8, 256 + 3 points -> 64 -> 16 and
back up; lmax 2, mmax 1, heads 2, k 8, 8 radial functions, a 64-d language condition; the
translation field at lmax 1 and the rotation field at lmax 3, mmax 2). `--policy` adds one
training step of each family's "cpu" preset on a synthetic store, every block switched between
the old forward and the new one.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "nn"))

from _so2_reference import v2_attention, v2_so2_conv  # noqa: E402

from equimanip.nn import GraphAttentionBlock, SO2Convolution  # noqa: E402


@dataclass(frozen=True)
class Size:
    """One block: b batch, n sources, q destinations (a subset of the sources unless
    `queries`), channels, SH degrees, heads, k neighbours, radial functions, condition."""

    name: str
    b: int
    n: int
    q: int
    c_src: int
    c_out: int
    lmax: int
    mmax: int
    heads: int
    k: int
    n_rbf: int
    cond_dim: int = 0
    queries: bool = False


SIZES = {
    "e3flow": [
        Size("e3flow.level1", 32, 256, 32, 8, 16, 2, 2, 4, 8, 16),
        Size("e3flow.level2", 32, 32, 8, 16, 32, 2, 2, 4, 8, 16),
        Size("e3flow.gripper", 32, 8, 1, 32, 32, 2, 2, 4, 8, 16, queries=True),
    ],
    "equact": [
        Size("equact.stem", 8, 259, 259, 16, 16, 2, 1, 2, 8, 8, 64),
        Size("equact.down1", 8, 64, 64, 16, 32, 2, 1, 2, 8, 8, 64),
        Size("equact.down2", 8, 16, 16, 32, 64, 2, 1, 2, 8, 8, 64),
        Size("equact.up2", 8, 64, 64, 32, 32, 2, 1, 2, 8, 8, 64),
        Size("equact.up1", 8, 259, 259, 16, 16, 2, 1, 2, 8, 8, 64),
        Size("equact.translation", 8, 259, 48, 16, 16, 1, 1, 2, 8, 8, 64, queries=True),
        Size("equact.rotation", 8, 259, 1, 16, 16, 3, 2, 2, 8, 8, 64, queries=True),
    ],
}


def _inputs(s: Size, seed: int = 0) -> tuple[GraphAttentionBlock, list, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    blk = GraphAttentionBlock(
        s.lmax, s.mmax, s.c_src, s.c_src, s.c_out, heads=s.heads, k=s.k, n_rbf=s.n_rbf,
        r_max=0.15, cond_dim=s.cond_dim, ffn_activation="gate",
    )  # fmt: skip
    m = (s.lmax + 1) ** 2
    xs = torch.rand(s.b, s.n, 3, generator=g) * 0.3  # a 30 cm scene
    fs = torch.randn(s.b, s.n, m, s.c_src, generator=g)
    if s.queries:
        xd = torch.rand(s.b, s.q, 3, generator=g) * 0.3
        fd = torch.randn(s.b, s.q, m, s.c_src, generator=g)
    else:  # samples of the sources (their self edges have length 0)
        xd, fd = xs[:, : s.q].clone(), fs[:, : s.q].clone()
    cond = torch.randn(s.b, s.cond_dim, generator=g) if s.cond_dim else None
    weight = torch.randn(s.b, s.q, m, s.c_out, generator=g)
    return blk, [xs, fs.requires_grad_(True), xd, fd.requires_grad_(True), None, cond], weight


def _new(blk: GraphAttentionBlock, xs, fs, xd, fd, idx, cond) -> torch.Tensor:
    return blk(xs, fs, xd, fd, idx=idx, cond=cond)


def _max_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / b.abs().max())


def _agreement(fns: dict[str, Callable], blk, args, weight) -> float:
    res = {}
    for key, fn in fns.items():
        out = fn(blk, *args)
        grads = torch.autograd.grad((out * weight).sum(), [args[1], args[3]])
        res[key] = (out, *grads)
    return max(_max_rel(a, b) for a, b in zip(res["new"], res["old"], strict=True))


def _time_alternately(cases: dict[str, Callable[[], object]], repeats: int, clock) -> dict:
    for fn in cases.values():  # warm-up (allocator, caches)
        fn()
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for key, fn in cases.items():
            t0 = clock()
            fn()
            times[key].append(clock() - t0)
    return {k: statistics.median(v) * 1e3 for k, v in times.items()}


def bench_block(s: Size, repeats: int, clock) -> dict:
    blk, args, weight = _inputs(s)
    fns = {"old": v2_attention, "new": _new}
    agree = _agreement(fns, blk, args, weight)

    def forward(fn):
        with torch.no_grad():
            fn(blk, *args)

    def train(fn):
        (fn(blk, *args) * weight).sum().backward()

    cases = {}
    for key, fn in fns.items():
        cases[f"{key} fwd"] = lambda fn=fn: forward(fn)
        cases[f"{key} fwd+bwd"] = lambda fn=fn: train(fn)
    ms = _time_alternately(cases, repeats, clock)
    return {"size": s, "edges": s.b * s.q * s.k, "agree": agree, **ms}


def bench_conv(e: int, lmax: int, mmax: int, c: int, repeats: int, clock) -> dict:
    """The public SO2Convolution alone (its own checks and rotations), e edges."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    conv = SO2Convolution(lmax, mmax, c, c, 8, extra_m0_out=16)
    x = torch.randn(e, (lmax + 1) ** 2, c, generator=g, requires_grad=True)
    v, ef = torch.randn(e, 3, generator=g), torch.rand(e, 8, generator=g)
    w, w_extra = torch.randn(x.shape, generator=g), torch.randn(e, 16, generator=g)
    fns = {"old": v2_so2_conv, "new": lambda conv, *a: conv(*a)}

    def forward(fn):
        with torch.no_grad():
            fn(conv, x, v, ef)

    def train(fn):
        out, extra = fn(conv, x, v, ef)
        ((out * w).sum() + (extra * w_extra).sum()).backward()

    cases = {}
    for key, fn in fns.items():
        cases[f"{key} fwd"] = lambda fn=fn: forward(fn)
        cases[f"{key} fwd+bwd"] = lambda fn=fn: train(fn)
    with torch.no_grad():
        agree = _max_rel(fns["new"](conv, x, v, ef)[0], fns["old"](conv, x, v, ef)[0])
    return {"edges": e, "agree": agree, **_time_alternately(cases, repeats, clock)}


def _row(name: str, r: dict) -> str:
    fwd, bwd = r["old fwd"] / r["new fwd"], r["old fwd+bwd"] / r["new fwd+bwd"]
    return (
        f"| {name} | {r['edges']} | {r['old fwd']:.1f} | {r['new fwd']:.1f} | {fwd:.2f} | "
        f"{r['old fwd+bwd']:.1f} | {r['new fwd+bwd']:.1f} | {bwd:.2f} | {r['agree']:.1e} |"
    )


def profile_block(s: Size, steps: int = 5) -> None:
    """Print the profile of the new block's forward + backward at size `s` (what is left)."""
    from torch.profiler import ProfilerActivity, profile

    blk, args, weight = _inputs(s)

    def step():
        (_new(blk, *args) * weight).sum().backward()

    step()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(steps):
            step()
    table = prof.key_averages(group_by_input_shape=True).table(
        sort_by="self_cpu_time_total", row_limit=40, max_name_column_width=28
    )
    print(f"profile of {steps} forward + backward steps of the new block at {s.name}:\n{table}")


def _policy_and_batch(family: str):
    """A "cpu"-preset policy fitted on a synthetic store, and one training batch of its size."""
    from equimanip.data import ReplayStore, make_synthetic_episodes, make_synthetic_store
    from equimanip.policies import config_class, make_policy

    torch.manual_seed(0)
    if family == "e3flow":  # batch 32, 256 encoded points, the wrist image
        store = make_synthetic_store(
            None, n_episodes=2, episode_len=40, n_points=300, wrist_rgb=(84, 84), seed=0
        )
        policy, b = make_policy(config_class("e3flow").cpu()), 32
    else:  # batch 8, 512 input points, colours and two instructions
        eps, meta = make_synthetic_episodes(8, 40, 600, rgb=True, seed=0)
        for e in eps:
            e["point_rgb"] = e["point_cloud"][..., 3:].copy()
            e["point_cloud"] = e["point_cloud"][..., :3].copy()
        meta["instructions"] = ["lift the box", "pick up the red box"] * 4
        store = ReplayStore.from_episodes(eps, meta)
        keys = ("point_cloud", "agent_pos", "gravity", "point_rgb")
        policy, b = make_policy(config_class("equact").cpu(obs_keys=keys)), 8
    ds = policy.make_dataset(store)
    policy.fit_normalizer(ds)
    return policy.train(), ds.get_batch(list(range(b)))


def bench_policy(family: str, repeats: int, clock) -> dict:
    """One training step (loss, backward) of the family's "cpu" preset, with every
    GraphAttentionBlock running the old forward or the new one, alternately."""
    policy, batch = _policy_and_batch(family)
    new_forward = GraphAttentionBlock.forward

    def old_forward(self, xyz_src, feat_src, xyz_dst, feat_dst, idx=None, cond=None):
        return v2_attention(self, xyz_src, feat_src, xyz_dst, feat_dst, idx, cond)

    def step(forward) -> float:
        GraphAttentionBlock.forward = forward
        try:
            torch.manual_seed(1)  # the same noise / candidates for both
            loss, _ = policy.compute_loss(batch)
            policy.zero_grad(set_to_none=True)
            loss.backward()
            return float(loss.detach())
        finally:
            GraphAttentionBlock.forward = new_forward

    losses = {"old": step(old_forward), "new": step(new_forward)}
    cases = {"old fwd+bwd": lambda: step(old_forward), "new fwd+bwd": lambda: step(new_forward)}
    ms = _time_alternately(cases, repeats, clock)
    return {"losses": losses, **ms}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--family", choices=["e3flow", "equact", "all"], default="all")
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--clock", choices=["thread", "wall"], default="thread")
    p.add_argument("--profile", metavar="SIZE", help="e.g. equact.stem: print its profile")
    p.add_argument("--no-conv", action="store_true", help="skip the SO2Convolution rows")
    p.add_argument(
        "--policy", action="store_true", help="also time one training step of each family"
    )
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    clock = time.thread_time if a.clock == "thread" else time.perf_counter
    sizes = [s for f, ss in SIZES.items() if a.family in (f, "all") for s in ss]
    if a.profile:
        by_name = {s.name: s for ss in SIZES.values() for s in ss}
        if a.profile not in by_name:
            p.error(f"--profile {a.profile!r}: choose one of {sorted(by_name)}")
        profile_block(by_name[a.profile])
        return
    print(f"torch {torch.__version__}, 1 thread, {a.clock} clock, median of {a.repeats} rounds")
    print("| block | edges | old fwd ms | new fwd ms | ratio | old fwd+bwd ms | new fwd+bwd ms "
          "| ratio | max rel diff |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for s in sizes:
        print(_row(s.name, bench_block(s, a.repeats, clock)), flush=True)
    if not a.no_conv:
        for lmax, mmax in ((2, 1), (2, 2)):
            r = bench_conv(16576, lmax, mmax, 16, a.repeats, clock)
            print(_row(f"SO2Convolution lmax {lmax} mmax {mmax} c 16", r), flush=True)
    if a.policy:
        for family in [f for f in SIZES if a.family in (f, "all")]:
            r = bench_policy(family, a.repeats, clock)
            old, new = r["old fwd+bwd"], r["new fwd+bwd"]
            print(
                f"{family} 'cpu' training step (loss + backward): old {old:.0f} ms, new "
                f"{new:.0f} ms, ratio {old / new:.2f}; loss old {r['losses']['old']:.6g}, "
                f"new {r['losses']['new']:.6g}",
                flush=True,
            )


if __name__ == "__main__":
    main()
