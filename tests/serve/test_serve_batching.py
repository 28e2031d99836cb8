"""Batching across clients: requests of different connections that arrive together run as one
forward of the policy, and every client gets the actions it gets alone (same seeds)."""

import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from equimanip.eval import controller_for, load_for_eval
from equimanip.serve import PolicyClient, PolicyServer, serve_in_thread
from equimanip.serve._batch import NotRowwise, predict_rows
from equimanip.serve.bench import _save_untrained, _window


class _Drawing:
    """predict_action that draws with every hooked function and signature, as samplers do."""

    def __init__(self, extra=None) -> None:
        self.extra = extra

    def predict_action(self, batch, generator=None):
        x = batch["x"]
        b = x.shape[0]
        draws = [
            torch.randn((b, 4, 3), generator=generator),
            torch.randn(b, 20, generator=generator, dtype=torch.float64),  # vectorised fill
            # as diffusers' randn_tensor calls it
            torch.randn((b, 2), generator=generator, device=None, dtype=None, layout=torch.strided),
            torch.rand(b, 2, generator=generator),
            torch.randint(0, 10, (b,), generator=generator),
            torch.randint(10, size=(b, 2), generator=generator),
        ]
        if self.extra is not None:
            draws.append(self.extra(b, generator))
        return torch.cat([d.reshape(b, -1).double() for d in draws] + [x.double()], 1)


def _rows(n: int) -> list[dict]:
    return [{"x": torch.full((1, 1), float(i))} for i in range(n)]


def test_each_row_draws_its_own_generators_noise_bit_for_bit():
    policy, seeds = _Drawing(), [3, 1, 4, 1_000_003]
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    outs = predict_rows(policy, _rows(4), gens)
    for i, s in enumerate(seeds):
        alone_gen = torch.Generator().manual_seed(s)
        assert torch.equal(outs[i], policy.predict_action(_rows(4)[i], alone_gen)), i
        assert torch.equal(gens[i].get_state(), alone_gen.get_state())  # advanced alike
    assert torch.randn.__name__ == "randn" and not hasattr(torch.randn, "__wrapped__")


@pytest.mark.parametrize(
    "extra",
    [lambda b, g: torch.randn(2 * b, generator=g),  # leading dim not the rows
     lambda b, g: torch.normal(0.0, 1.0, (b,), generator=g),  # drawn past the hook
     lambda b, g: torch.randperm(b, generator=g)],
)  # fmt: skip
def test_a_draw_that_does_not_split_by_row_is_refused_with_generators_restored(extra):
    gens = [torch.Generator().manual_seed(s) for s in range(3)]
    states = [g.get_state() for g in gens]
    with pytest.raises(NotRowwise):
        predict_rows(_Drawing(extra), _rows(3), gens)
    assert all(torch.equal(g.get_state(), s) for g, s in zip(gens, states))
    assert not hasattr(torch.randn, "__wrapped__")  # the hook is gone


_FAMILY_INPUTS = {"equact": {"instruction": ["pick up the box"]}}


@pytest.mark.parametrize("name", ["dp", "dp3", "equibot", "e3flow", "equact"])
def test_every_family_batched_equals_its_rows_alone(name, tmp_path):
    """Each family's predict_action on 4 rows with 4 seeds equals each row alone (float32
    rounding of batched kernels aside): no family mixes rows or draws noise unsplittably."""
    policy, info = load_for_eval(_save_untrained(tmp_path / "run", name, "tiny", 48))
    meta = PolicyServer(policy, info).metadata
    rows = []
    for i in range(4):
        w = _window(meta, 48, seed=i)
        rows.append({k: torch.from_numpy(v)[None] for k, v in w.items()})
        rows[-1].update(_FAMILY_INPUTS.get(name, {}))
    outs = predict_rows(policy, rows, [torch.Generator().manual_seed(10 + i) for i in range(4)])
    for i, row in enumerate(rows):
        alone = policy.predict_action(row, generator=torch.Generator().manual_seed(10 + i))
        torch.testing.assert_close(outs[i], alone, rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def cloud_run(tmp_path_factory) -> Path:
    return _save_untrained(tmp_path_factory.mktemp("batch") / "run", "dp3", "tiny", 32)


def _together(n: int, fn) -> list:
    """fn(i) in n threads started together; their results (the first error is raised)."""
    out, errors, barrier = [None] * n, [], threading.Barrier(n)

    def run(i: int) -> None:
        try:
            out[i] = fn(i, barrier)
        except Exception as err:
            errors.append(err)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    if errors:
        raise errors[0]
    return out


def test_concurrent_infer_clients_get_their_own_chunks_and_form_batches(cloud_run):
    """Six clients infer at once (seeded by their resets, 4 requests each), four with 32-point
    clouds and two with 40: the same chunks as each client's requests alone, batches formed
    (only of one cloud size), and the stats say so."""
    policy, info = load_for_eval(cloud_run)
    meta = PolicyServer(policy, info).metadata
    n_pts = [32, 32, 32, 32, 40, 40]
    windows = [[_window(meta, n_pts[i], seed=10 * i + k) for k in range(4)] for i in range(6)]
    server = PolicyServer(policy, info, max_batch=8, batch_window_ms=200.0)

    def client(i, barrier):
        with PolicyClient(url) as c:
            c.reset(seed=100 + i)
            barrier.wait(30)
            got = [c.infer(w) for w in windows[i]]
            return got, c.request({"type": "stats"}, "stats")

    with serve_in_thread(server) as url:
        results = _together(6, client)
    for i in range(6):
        gen = torch.Generator().manual_seed(100 + i)
        for k, w in enumerate(windows[i]):
            batch = {key: torch.from_numpy(v)[None] for key, v in w.items()}
            want = policy.predict_action(batch, generator=gen)[0].numpy()
            np.testing.assert_allclose(results[i][0][k], want, rtol=1e-5, atol=1e-5)
    stats = server.stats
    assert stats["batched_forwards"] >= 1 and 2 <= stats["largest_batch"] <= 4, stats
    assert stats["forwards"] < 24 and stats["batched_rows"] <= 24, stats
    assert results[0][1]["type"] == "stats" and results[0][1]["largest_batch"] >= 2


def _keyframe_frames(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    rot = np.eye(3).reshape(-1)
    cloud = (0.1 * rng.normal(size=(48, 3))).astype(np.float32)
    return [
        {
            "point_cloud": cloud + np.float32(0.002 * t),
            "agent_pos": np.float32(np.concatenate([0.05 * rng.normal(size=3), rot, [0.5]])),
            "gravity": np.array([0, 0, -1], np.float32),
            "instruction": "pick up the box",
        }
        for t in range(n)
    ]


def test_concurrent_keyframe_clients_act_as_alone():
    """Four EquAct clients step episodes at once: their keyframes are predicted in batches
    (KeyframeController's begin_act / end_act) and every action equals the evaluator's own
    controller stepping the same frames with the same seed."""
    with tempfile.TemporaryDirectory() as tmp:
        run = _save_untrained(Path(tmp) / "run", "equact", "tiny", 48)
        policy, info = load_for_eval(run)
        frames = [_keyframe_frames(6, seed=i) for i in range(4)]
        server = PolicyServer(policy, info, batch_window_ms=200.0)

        def client(i, barrier):
            with PolicyClient(url) as c:
                c.reset(seed=7 + i)
                barrier.wait(30)
                return [c.act(f) for f in frames[i]]

        with serve_in_thread(server) as url:
            got = _together(4, client)
        assert server.metadata["controller"] == "KeyframeController"
        for i in range(4):
            ctrl = controller_for(load_for_eval(run)[0], 7 + i)
            ctrl.reset()
            want = np.stack([ctrl.act(f) for f in frames[i]])
            np.testing.assert_allclose(np.stack(got[i]), want, rtol=1e-5, atol=1e-5)
        assert server.batched_forwards >= 1 and server.largest_batch >= 2, server.stats


def test_batching_settings_are_checked_and_published(tiny_run):
    policy, info = load_for_eval(tiny_run)
    for kw, msg in ((dict(max_batch=0), "max_batch=0"), (dict(max_batch=2.0), "max_batch=2.0"),
                    (dict(batch_window_ms=-1), "batch_window_ms=-1")):  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            PolicyServer(policy, info, **kw)
    meta = PolicyServer(policy, info, max_batch=4, batch_window_ms=2.5).metadata
    assert (meta["max_batch"], meta["batch_window_ms"]) == (4, 2.5)
