"""Point ops: FPS and kNN against brute force, invariance under rigid motions, bad input."""

import pytest
import torch

from equimanip.geometry import SE3
from equimanip.nn._points import farthest_point_sampling, gather_points, knn, subset_indices


def _brute_fps(xyz: torch.Tensor, m: int, first: int) -> list[int]:
    out = [first]
    for _ in range(m - 1):
        d = torch.stack([(xyz - xyz[j]).norm(dim=-1) for j in out]).min(0).values
        out.append(int(d.argmax()))
    return out


def test_fps_matches_brute_force_and_is_deterministic():
    gen = torch.Generator().manual_seed(0)
    xyz = torch.randn(3, 50, 3, generator=gen, dtype=torch.float64)
    idx = farthest_point_sampling(xyz, 12)
    assert idx.shape == (3, 12) and idx.dtype == torch.long
    for b in range(3):
        assert idx[b].tolist() == _brute_fps(xyz[b], 12, 0)
    torch.testing.assert_close(idx, farthest_point_sampling(xyz, 12))
    assert len(set(idx[0].tolist())) == 12


def test_fps_random_start_uses_generator():
    xyz = torch.randn(4, 40, 3, generator=torch.Generator().manual_seed(1))
    a = farthest_point_sampling(xyz, 8, start=torch.Generator().manual_seed(5))
    b = farthest_point_sampling(xyz, 8, start="random", generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b)
    for i in range(4):
        assert a[i].tolist() == _brute_fps(xyz[i].double(), 8, int(a[i, 0]))


def test_fps_invariant_under_rigid_motion():
    xyz = torch.randn(2, 64, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    g = SE3.random(translation_range=3.0, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(
        farthest_point_sampling(g.apply_points(xyz), 16), farthest_point_sampling(xyz, 16)
    )


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fps_on_a_regular_pattern_is_the_same_in_a_rotated_copy(dtype):
    """A 6 x 6 grid of points (as a ray-cast depth image gives) has many exactly equal
    distances; a rotated copy breaks them by rounding. With the default tie tolerance every
    rotation gives the canonical indices; with exact maxima only (tie_rtol=0) they differ."""
    g = torch.arange(6, dtype=torch.float64) * 0.01
    grid = torch.stack(torch.meshgrid(g, g, 0 * g, indexing="ij"), -1).reshape(1, -1, 3)
    grid = (grid - grid.mean(1, keepdim=True)).to(dtype)
    gens = [torch.Generator().manual_seed(s) for s in range(20)]
    rotations = [SE3.random(generator=gen).rotation.to(dtype) for gen in gens]
    for tol, same in ((None, 20), (0.0, 0)):
        ref = farthest_point_sampling(grid, 20, tie_rtol=tol)
        hits = [torch.equal(ref, farthest_point_sampling(grid @ r.T, 20, tie_rtol=tol))
                for r in rotations]  # fmt: skip
        assert sum(hits) == same, (dtype, tol, sum(hits))
    with pytest.raises(ValueError, match="tie_rtol"):
        farthest_point_sampling(grid, 2, tie_rtol=1.5)


@pytest.mark.parametrize("chunk", [None, 7])
def test_knn_matches_brute_force(monkeypatch, chunk):
    import equimanip.nn._points as P

    if chunk is not None:  # force several query chunks
        monkeypatch.setattr(P, "_KNN_CHUNK_ELEMENTS", chunk * 2 * 30)
    gen = torch.Generator().manual_seed(4)
    q, s = torch.randn(2, 25, 3, generator=gen), torch.randn(2, 30, 3, generator=gen)
    idx, dist = knn(q, s, 5)
    d = torch.cdist(q.double(), s.double())
    ref = d.topk(5, dim=-1, largest=False)
    torch.testing.assert_close(idx, ref.indices)
    torch.testing.assert_close(dist, ref.values.float())
    torch.testing.assert_close(dist, (gather_points(s, idx) - q.unsqueeze(2)).norm(dim=-1))


def test_knn_invariant_under_rigid_motion():
    gen = torch.Generator().manual_seed(6)
    q, s = (
        torch.randn(1, 20, 3, generator=gen, dtype=torch.float64),
        torch.randn(1, 40, 3, generator=gen, dtype=torch.float64),
    )
    g = SE3.random(translation_range=2.0, generator=gen)
    i0, d0 = knn(q, s, 8)
    i1, d1 = knn(g.apply_points(q), g.apply_points(s), 8)
    torch.testing.assert_close(i1, i0)
    torch.testing.assert_close(d1, d0)


def test_gather_points_shapes():
    x = torch.arange(2 * 5 * 2, dtype=torch.float32).view(2, 5, 2)
    idx = torch.tensor([[[0, 4]], [[3, 3]]])  # (2, 1, 2)
    out = gather_points(x, idx)
    assert out.shape == (2, 1, 2, 2)
    torch.testing.assert_close(out[1, 0, 0], x[1, 3])
    torch.testing.assert_close(out[0, 0, 1], x[0, 4])


def test_bad_inputs_raise():
    xyz = torch.randn(1, 10, 3)
    with pytest.raises(ValueError, match=r"k=11.*n=10"):
        knn(xyz, xyz, 11)
    with pytest.raises(ValueError, match=r"m=11.*n=10"):
        farthest_point_sampling(xyz, 11)
    bad = xyz.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="source contains NaN"):
        knn(xyz, bad, 2)
    with pytest.raises(ValueError, match="xyz contains NaN"):
        farthest_point_sampling(bad, 2)
    with pytest.raises(ValueError, match=r"query must have shape \(b, n, 3\)"):
        knn(torch.randn(10, 3), xyz, 2)
    with pytest.raises(ValueError, match="batch sizes differ"):
        knn(torch.randn(2, 4, 3), xyz, 2)
    with pytest.raises(ValueError, match="start"):
        farthest_point_sampling(xyz, 2, start="last")


def test_subset_indices_evenly_spaced_or_random_per_sample():
    fixed = subset_indices(3, 10, 4)
    assert fixed.tolist() == [[0, 3, 6, 9]] * 3
    assert subset_indices(2, 5, 0).tolist() == [list(range(5))] * 2  # 0: all
    assert subset_indices(2, 5, 8).shape == (2, 5)  # never more than n
    torch.manual_seed(0)
    drawn = subset_indices(3, 10, 4, random=True)
    assert drawn.shape == (3, 4) and int(drawn.max()) < 10
    assert all(len(set(row)) == 4 for row in drawn.tolist())  # distinct within a sample
    assert len({tuple(row) for row in drawn.tolist()}) == 3  # its own draw per sample
