"""Latency and throughput of the policy server against local inference, in one run.

    python -m equimanip.commands.serve_bench           # dp3 "cpu" preset, 1024 points, 8 clients
    python -m equimanip.commands.serve_bench --run runs/dp3 --clients 8 --seconds 20

Each request is one ``infer`` (an observation window -> a sampled chunk: one call of the
policy), so local and remote rows time the same work: ``local`` calls ``predict_action`` in
this process; ``remote`` rows send the window over loopback to an ``equimanip serve`` started
in a subprocess (``--in-process``: a thread of this one) with the same torch threads, from 1
client and from ``--clients`` clients at once (each its own connection and thread), first to
a server that runs every request alone (``--max-batch 1``: one inference at a time), then to
one that batches the requests of different clients (``--max-batch``, ``--batch-window-ms``);
its row names the batches it formed (from the server's ``stats``). Latency is per request as
the caller sees it; throughput is requests per second of wall clock. Without ``--run``, an
untrained policy of ``--policy`` / ``--preset`` is saved to a temporary run (the time per call
does not depend on the weights).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["bench", "markdown"]


def _save_untrained(root: Path, name: str, preset: str, n_points: int) -> Path:
    import torch

    from equimanip.data import make_synthetic_store
    from equimanip.policies import config_class, make_policy, save_policy

    cls = config_class(name)
    cfg = cls.tiny() if preset == "tiny" else cls.cpu() if preset == "cpu" else cls()
    torch.manual_seed(0)
    policy = make_policy(cfg)
    policy.fit_normalizer(make_synthetic_store(None, n_episodes=2, episode_len=24,
                                               n_points=n_points))  # fmt: skip
    save_policy(policy, root / "policy")
    (root / "data.json").write_text(json.dumps({"task": None, "n_points": n_points}))
    return root


def _window(meta: dict, n_points: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A random observation window ``{key: (n_obs_steps, *frame)}`` of the metadata's shapes."""
    rng = np.random.default_rng(seed)
    t, out = meta["n_obs_steps"], {}
    for k, s in meta["obs"].items():
        dims = s["shape"] or [3]  # an image of free size: the benchmark's 84 px
        shape = [t] + [n_points if d == "n" else 84 if isinstance(d, str) else d for d in dims]
        if s["dtype"] == "uint8":
            out[k] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        elif k == "point_rgb":
            out[k] = rng.uniform(0, 1, size=shape).astype(np.float32)
        else:
            out[k] = (0.1 * rng.normal(size=shape)).astype(np.float32)
    return out


def _has_points(meta: dict) -> bool:
    return any(isinstance(d, str) for s in meta["obs"].values() for d in (s["shape"] or ()))


def _row(label: str, clients: int, latencies: list[float], wall: float) -> dict[str, Any]:
    ms = 1e3 * np.asarray(latencies)
    return {
        "mode": label,
        "clients": clients,
        "requests": len(ms),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "throughput_per_s": len(ms) / wall,
        "mean_batch": 1.0,
    }


def _local(run: Path, window: dict, seconds: float) -> dict[str, Any]:
    import torch

    from equimanip.eval import load_for_eval

    policy = load_for_eval(run)[0]
    batch = {k: torch.from_numpy(v)[None] for k, v in window.items()}
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        policy.predict_action(batch, generator=gen)  # warm-up
        lat, t0 = [], time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            t = time.perf_counter()
            policy.predict_action(batch, generator=gen)
            lat.append(time.perf_counter() - t)
    return _row("local (in process)", 1, lat, time.perf_counter() - t0)


def _remote(
    url: str, window: dict, clients: int, seconds: float, label: str = "remote (loopback)"
) -> dict[str, Any]:
    from .client import PolicyClient

    conns = [PolicyClient(url) for _ in range(clients)]
    for c in conns:
        c.reset(seed=0)
        c.infer(window)  # warm-up
    before = conns[0].request({"type": "stats"}, "stats")
    lat: list[list[float]] = [[] for _ in range(clients)]
    errors: list[BaseException] = []
    start = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def loop(i: int) -> None:
        try:
            start.wait()
            while time.perf_counter() < stop_at[0]:
                t = time.perf_counter()
                conns[i].infer(window)
                lat[i].append(time.perf_counter() - t)
        except BaseException as err:  # reported in the caller's thread
            errors.append(err)

    threads = [threading.Thread(target=loop, args=(i,), daemon=True) for i in range(clients)]
    for th in threads:
        th.start()
    stop_at[0] = time.perf_counter() + seconds
    t0 = time.perf_counter()
    start.wait()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    after = conns[0].request({"type": "stats"}, "stats") if not errors else before
    for c in conns:
        c.close()
    if errors:
        raise errors[0]
    row = _row(label, clients, [x for xs in lat for x in xs], wall)
    forwards = after["forwards"] - before["forwards"]
    if forwards > 0:  # requests per call of the policy (the last requests may still run)
        row["mean_batch"] = (after["requests"] - before["requests"] - 1) / forwards
    return row


@contextlib.contextmanager
def _server(
    run: Path, threads: int, in_process: bool, max_batch: int = 1, window_ms: float = 5.0
) -> Iterator[str]:
    if in_process:
        from .server import PolicyServer, serve_in_thread

        server = PolicyServer.from_run(run, threads=threads, max_batch=max_batch,
                                       batch_window_ms=window_ms)  # fmt: skip
        with serve_in_thread(server) as url:
            yield url
        return
    cmd = [sys.executable, "-m", "equimanip", "serve", "--run", str(run), "--port", "0",
           "--threads", str(threads), "--max-batch", str(max_batch),
           "--batch-window-ms", str(window_ms)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        for line in proc.stderr:  # its first line names the URL once it listens
            lines.append(line)
            if m := re.search(r"on (ws://\S+)", line):
                break
        else:
            raise RuntimeError("the server did not start:\n" + "".join(lines))
        threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep the pipe drained
        yield m.group(1)
    finally:
        proc.terminate()
        proc.wait(30)


def bench(
    run: str | os.PathLike | None = None,
    *,
    policy: str = "dp3",
    preset: str = "cpu",
    clients: int = 8,
    seconds: float = 10.0,
    threads: int | None = None,
    n_points: int = 1024,
    max_batch: int = 8,
    batch_window_ms: float = 5.0,
    in_process: bool = False,
) -> dict[str, Any]:
    """Rows ``{mode, clients, requests, p50_ms, p99_ms, throughput_per_s, mean_batch}`` for
    local inference, 1 remote client and ``clients`` remote clients of a server that runs
    every request alone, and ``clients`` clients of a batching server (``max_batch`` > 1 and
    ``clients`` > 1), plus the machine they ran on; ``batched_speedup``: the batching row's
    throughput over the unbatched row's with the same clients (None without both)."""
    import torch

    from equimanip.eval import load_for_eval

    from .server import default_threads

    threads = threads or default_threads()
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(run) if run is not None else _save_untrained(Path(tmp) / "run", policy,
                                                                 preset, n_points)  # fmt: skip
        from .server import PolicyServer

        meta = PolicyServer(*load_for_eval(path)).metadata
        window = _window(meta, n_points)
        rows = [_local(path, window, seconds)]
        with _server(path, threads, in_process) as url:  # one inference at a time
            rows.append(_remote(url, window, 1, seconds))
            if clients > 1:
                rows.append(_remote(url, window, clients, seconds))
        if clients > 1 and max_batch > 1:
            with _server(path, threads, in_process, max_batch, batch_window_ms) as url:
                rows.append(_remote(url, window, clients, seconds, "remote, batched"))
    speedup = None
    if rows[-1]["mode"] == "remote, batched":
        speedup = rows[-1]["throughput_per_s"] / rows[-2]["throughput_per_s"]
    return {
        "policy": meta["policy"] + ("" if run is not None else f" ({preset}, untrained)"),
        "n_points": n_points if _has_points(meta) else None,
        "torch_threads": threads,
        "server": "thread" if in_process else "subprocess",
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, load average "
        + "/".join(f"{x:.1f}" for x in os.getloadavg()),
        "seconds_per_row": seconds,
        "max_batch": max_batch,
        "batch_window_ms": batch_window_ms,
        "rows": rows,
        "batched_speedup": speedup,
    }


def markdown(res: dict[str, Any]) -> str:
    lines = [
        f"{res['policy']}, {res['n_points']} points, torch threads {res['torch_threads']}, "
        f"server in a {res['server']}; {res['machine']}; {res['seconds_per_row']:g} s per row",
        "",
        "| mode | clients | requests | p50 ms | p99 ms | requests/s | requests per forward |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["rows"]:
        lines.append(
            f"| {r['mode']} | {r['clients']} | {r['requests']} | {r['p50_ms']:.1f} | "
            f"{r['p99_ms']:.1f} | {r['throughput_per_s']:.1f} | {r['mean_batch']:.2f} |"
        )
    if res.get("batched_speedup") is not None:
        lines += ["", f"batched / unbatched throughput, {res['rows'][-1]['clients']} clients: "
                  f"{res['batched_speedup']:.2f}x (max batch {res['max_batch']}, window "
                  f"{res['batch_window_ms']:g} ms)"]  # fmt: skip
    return "\n".join(lines)
