"""Time the equivariant ops side by side, in one run (`equimanip bench ops`: its arguments,
the settings `run` reads, are `equimanip.commands.bench_ops.Args`).

Rows (forward only, `torch.no_grad`, median of `repeats` after a warm-up):
  - `so2_conv`: equimanip's SO2Convolution (lmax, mmax, c -> c) on n_points x k edges, including
    the per-edge frame (rotation + Wigner-D) and its radial MLP;
  - `e3nn_tp_unshared`: e3nn 0.6 `FullyConnectedTensorProduct(feat x Y(edge), feat)` with
    `shared_weights=False` and per-edge weights from a radial MLP (as e3nn's point convolution),
    over the same irreps (`c x 0e + c x 1o + ... + c x lmax`), in edge chunks to bound memory;
  - `e3nn_tp_shared`: the same tensor product with shared weights and no radial MLP (cheaper
    for e3nn). For both e3nn rows the edge harmonics and e3nn's input layout are precomputed
    outside the timing (favourable to e3nn);
  - SH evaluation, Wigner-D (equimanip and e3nn), kNN and FPS at the policies' sizes.
  - `so2_conv fwd+bwd`: the same convolution, forward and backward (input and parameter
    gradients) of a random projection of its output;
  - `matmul 1024x1024`: the matmul ceiling of this machine at the run's thread count.
Ratios: e3nn time / so2_conv time. The acceptance floor is a ratio >= 5 against the
like-for-like e3nn row (`e3nn_tp_unshared`: both convolutions condition on the edge length).

FLOPs (`so2_conv_flops`, printed beside the so2_conv rows with GFLOP/s and the % of the
ceiling): 2 per multiply-add of the matmuls the layer needs, the radial MLP (edge_dim -> 64 ->
64 -> n_rad), the per-m mixing blocks (fc_m0 with its extra outputs, each m >= 1 block as its
(2 n_m c_in) x (2 n_m c_out) real matrix) and the rotations into and out of the edge frame
counted by the nonzero entries of the kept rows of D (block-diagonal: row (l, m) has 2l + 1).
Not counted: the Wigner-D construction, elementwise work (SiLU, the radial scaling), the dense
zeros the rotation matmul multiplies. Backward: input and weight gradients of every matmul,
except the first radial layer's input (edge features need no gradient) and D (constant).
The "per-m" percentage counts the mixing blocks alone (the count issue 32 quoted).
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["format_table", "matmul_ceiling", "run", "so2_conv_flops"]


def _time_round_robin(fns: list[Callable[[], object]], repeats: list[int]) -> list[float]:
    """Median wall time (ms) of each fn; the rounds interleave the fns, so that a shared
    machine's changing load hits every row alike (the ratios stay meaningful)."""
    for fn in fns:
        fn()  # warm-up (e3nn compiles its code on first call)
    times: list[list[float]] = [[] for _ in fns]
    for r in range(max(repeats)):
        for i, fn in enumerate(fns):
            if r < repeats[i]:
                t0 = time.perf_counter()
                fn()
                times[i].append(time.perf_counter() - t0)
    return [1e3 * statistics.median(t) for t in times]


def so2_conv_flops(conv, edges: int, backward: bool = False) -> dict[str, int]:
    """FLOPs of `edges` edges of an SO2Convolution (see the module docstring for what counts):
    {"radial", "mix", "rotation", "total"}; `backward=True` gives forward + backward."""
    lin = [m for m in conv.radial if isinstance(m, torch.nn.Linear)]
    radial_macs = [layer.in_features * layer.out_features for layer in lin]
    mix_macs = conv.fc_m0.in_features * conv.fc_m0.out_features
    mix_macs += sum(fc.in_features * 2 * fc.out_features for fc in conv.fc_m)  # [[W1,-W2],[W2,W1]]
    order = [(l, 0) for l in range(conv.lmax + 1)]
    for m in range(1, conv.mmax + 1):
        order += [(l, s * m) for s in (1, -1) for l in range(m, conv.lmax + 1)]
    d_nonzeros = sum(2 * l + 1 for l, _ in order)  # kept rows of the block-diagonal D
    rot_macs = d_nonzeros * (conv.c_in + conv.c_out)  # D x (in) and D^T y (out)
    if backward:  # + input and weight gradients; the first layer's input and D need none
        radial = sum(radial_macs) + radial_macs[0] + 2 * sum(radial_macs[1:])
        mix, rot = 3 * mix_macs, 2 * rot_macs
    else:
        radial, mix, rot = sum(radial_macs), mix_macs, rot_macs
    out = {"radial": 2 * radial * edges, "mix": 2 * mix * edges, "rotation": 2 * rot * edges}
    out["total"] = sum(out.values())
    return out


def matmul_ceiling(n: int = 1024, repeats: int = 5) -> float:
    """GFLOP/s of an n x n float32 matmul at torch's current thread count (median of repeats)."""
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(n, n, generator=gen), torch.randn(n, n, generator=gen)
    a @ b  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def _machine() -> str:
    return (
        f"{platform.machine()} {platform.processor() or platform.system()}, "
        f"{os.cpu_count()} CPU cores visible, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), no GPU"
    )


_MM: list[torch.Tensor] = []  # the ceiling row's operands (set in _run)


def _e3nn_layout(x: torch.Tensor, lmax: int) -> torch.Tensor:
    """(E, M, c) degree-major -> e3nn's (E, sum_l c (2l+1)), mul-major within each irrep."""
    parts = [x[:, l * l : (l + 1) ** 2, :].transpose(1, 2).flatten(1) for l in range(lmax + 1)]
    return torch.cat(parts, dim=1).contiguous()


def run(args: Any) -> dict:
    """Run every row; returns {"machine", "config", "rows": [{name, ms, size}], "ratios"}.

    args: the settings (`equimanip.commands.bench_ops.Args`: quick, repeats, threads, lmax,
    mmax, channels, points, k, cloud, seed)."""
    threads_before = torch.get_num_threads()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        return _run(args)
    finally:
        torch.set_num_threads(threads_before)


def _run(args: Any) -> dict:
    from e3nn import o3

    from ..geometry import random_rotation_matrix
    from ..nn._points import farthest_point_sampling, knn
    from ..nn._so2_conv import SO2Convolution, radial_mlp
    from ..reps import spherical_harmonics, wigner_D

    gen = torch.Generator().manual_seed(args.seed)
    lmax, c, e = args.lmax, args.channels, args.points * args.k
    m, n_rbf = (lmax + 1) ** 2, 16
    x = torch.randn(e, m, c, generator=gen)
    vec = torch.randn(e, 3, generator=gen)
    rbf = torch.rand(e, n_rbf, generator=gen)
    rows: list[dict] = []
    fns: list[Callable[[], object]] = []
    reps: list[int] = []

    def add(name: str, fn: Callable[[], object], size: str, repeats: int = args.repeats) -> None:
        rows.append({"name": name, "size": size})
        fns.append(fn)
        reps.append(repeats)

    edges = f"{args.points}x{args.k} edges, lmax {lmax}, {c} ch"
    convs: dict[str, tuple] = {}  # row name -> (conv, backward) for the FLOP columns
    conv = SO2Convolution(lmax, args.mmax, c, c, n_rbf)
    x_grad = x.clone().requires_grad_(True)
    proj = torch.randn(x.shape, generator=gen)

    def conv_train(cv) -> None:
        (cv(x_grad, vec, rbf) * proj).sum().backward()
        cv.zero_grad(set_to_none=True)
        x_grad.grad = None

    with torch.no_grad():
        add(f"so2_conv (mmax {args.mmax})", lambda: conv(x, vec, rbf), edges)
        convs[f"so2_conv (mmax {args.mmax})"] = (conv, False)
        if args.mmax != lmax:
            conv_full = SO2Convolution(lmax, lmax, c, c, n_rbf)
            add(f"so2_conv (mmax {lmax})", lambda: conv_full(x, vec, rbf), edges)
            convs[f"so2_conv (mmax {lmax})"] = (conv_full, False)
    name = f"so2_conv fwd+bwd (mmax {args.mmax})"
    add(name, lambda: torch.enable_grad()(conv_train)(conv), edges)
    convs[name] = (conv, True)
    add("matmul 1024x1024", lambda: _MM[0] @ _MM[1], "float32")
    _MM[:] = [torch.randn(1024, 1024, generator=gen), torch.randn(1024, 1024, generator=gen)]
    with torch.no_grad():
        irreps = o3.Irreps([(c, (l, (-1) ** l)) for l in range(lmax + 1)])
        irreps_sh = o3.Irreps.spherical_harmonics(lmax)
        x_e3nn = _e3nn_layout(x, lmax)
        sh = o3.spherical_harmonics(irreps_sh, vec, normalize=True, normalization="component")

        tp_u = o3.FullyConnectedTensorProduct(irreps, irreps_sh, irreps, shared_weights=False)
        mlp = radial_mlp([n_rbf, 64, tp_u.weight_numel])
        chunk = max(1, (1 << 25) // tp_u.weight_numel)  # ~128 MiB of weights per chunk

        def e3nn_unshared() -> torch.Tensor:
            outs = [
                tp_u(x_e3nn[s : s + chunk], sh[s : s + chunk], mlp(rbf[s : s + chunk]))
                for s in range(0, e, chunk)
            ]
            return torch.cat(outs)

        add(
            "e3nn_tp_unshared (+radial MLP)",
            e3nn_unshared,
            f"{edges}, {tp_u.weight_numel} weights/edge",
        )
        tp_s = o3.FullyConnectedTensorProduct(irreps, irreps_sh, irreps, shared_weights=True)
        add("e3nn_tp_shared", lambda: tp_s(x_e3nn, sh), edges)

        add("sh (equimanip)", lambda: spherical_harmonics(lmax, vec), f"{e} vectors")
        add(
            "sh (e3nn)",
            lambda: o3.spherical_harmonics(irreps_sh, vec, True, "component"),
            f"{e} vectors",
        )
        rot = random_rotation_matrix(e, generator=gen)
        add("wigner_D (equimanip)", lambda: wigner_D(lmax, rot), f"{e} rotations")
        add(
            "wigner_D (e3nn)",
            lambda: irreps_sh.D_from_matrix(rot),
            f"{e} rotations",
            repeats=min(args.repeats, 3),
        )
        cloud = torch.randn(1, args.cloud, 3, generator=gen)
        add("knn", lambda: knn(cloud, cloud, args.k), f"{args.cloud} -> {args.cloud}, k {args.k}")
        add(
            "fps",
            lambda: farthest_point_sampling(cloud, args.cloud // 4),
            f"{args.cloud} -> {args.cloud // 4}",
        )
        for row, ms in zip(rows, _time_round_robin(fns, reps)):
            row["ms"] = ms
    ms = {r["name"]: r["ms"] for r in rows}
    ceiling = 2 * 1024**3 / (ms["matmul 1024x1024"] * 1e-3) / 1e9  # GFLOP/s
    flops = {}
    for name, (cv, backward) in convs.items():
        count = so2_conv_flops(cv, e, backward=backward)
        gflops = count["total"] / (ms[name] * 1e-3) / 1e9
        per_m = count["mix"] / (ms[name] * 1e-3) / 1e9
        flops[name] = {
            **count,
            "gflops": gflops,
            "pct_of_ceiling": 100 * gflops / ceiling,
            "pct_of_ceiling_per_m": 100 * per_m / ceiling,
        }
    t_so2 = ms[f"so2_conv (mmax {args.mmax})"]
    t_u, t_s = ms["e3nn_tp_unshared (+radial MLP)"], ms["e3nn_tp_shared"]

    return {
        "machine": _machine(),
        "config": {
            "lmax": lmax,
            "mmax": args.mmax,
            "channels": c,
            "points": args.points,
            "k": args.k,
            "cloud": args.cloud,
            "repeats": args.repeats,
        },
        "rows": rows,
        "ceiling": {
            "name": "matmul 1024x1024",
            "gflops": ceiling,
            "threads": torch.get_num_threads(),
        },
        "flops": flops,
        "ratios": {
            "e3nn_tp_unshared / so2_conv": t_u / t_so2,
            "e3nn_tp_shared / so2_conv": t_s / t_so2,
        },
    }


def format_table(res: dict) -> str:
    """The human-readable table of a `run` result."""
    lines = [f"equimanip bench ops  ({res['machine']})", f"{'op':<32} {'median ms':>10}  size"]
    lines += [f"{r['name']:<32} {r['ms']:>10.2f}  {r['size']}" for r in res["rows"]]
    ceil = res["ceiling"]
    lines.append(
        f"matmul ceiling ({ceil['name']}, {ceil['threads']} thread(s)): "
        f"{ceil['gflops']:.1f} GFLOP/s"
    )
    for name, f in res["flops"].items():
        lines.append(
            f"{name}: {f['total'] / 1e6:.1f} MFLOP assumed (radial {f['radial'] / 1e6:.1f}, "
            f"per-m blocks {f['mix'] / 1e6:.1f}, rotations {f['rotation'] / 1e6:.1f}), "
            f"{f['gflops']:.1f} GFLOP/s = {f['pct_of_ceiling']:.0f}% of ceiling "
            f"(per-m blocks alone {f['pct_of_ceiling_per_m']:.0f}%)"
        )
    lines += [f"ratio {name}: {v:.1f}x" for name, v in res["ratios"].items()]
    return "\n".join(lines)
