import pytest
import torch

from equimanip.geometry import rotation_6d_to_matrix
from equimanip.testing import (
    TOLERANCES,
    Action,
    Direction,
    Invariant,
    Point,
    PointCloud,
    Vector,
    assert_equivariant,
    equivariance_error,
)


def _points(n=32, seed=0):
    return torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_centroid_is_sim3_equivariant():
    assert_equivariant(lambda x: x.mean(0), _points(), Point(), Point(), group="sim3")


def test_spread_is_invariant_under_se3_and_scales_under_sim3():
    spread = lambda x: (x - x.mean(0)).norm(dim=-1).mean()[None]
    assert_equivariant(spread, _points(), Point(), Invariant(), group="se3")
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(spread, _points(), Point(), Invariant(), group="sim3")


def test_a_non_equivariant_function_fails():
    # per-axis min-max normalisation: the pitfall the DESIGN warns about
    minmax = lambda x: (x - x.amin(0)) / (x.amax(0) - x.amin(0))
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(minmax, _points(), Point(), Point(), group="so3")
    # a fixed "up" direction leaks the world frame
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(
            lambda d: torch.cross(d, up.to(d.dtype).expand_as(d), dim=-1),
            _points(4),
            Direction(),
            Direction(),
            group="so3",
        )


def test_report_contains_both_dtypes_and_small_errors():
    rep = equivariance_error(lambda x: x - x.mean(0), _points(), Point(), Vector(), group="sim3")
    assert set(rep.errors) == {torch.float64, torch.float32}
    assert rep.worst(torch.float64) < TOLERANCES["exact"][torch.float64]
    assert rep.worst(torch.float32) < TOLERANCES["exact"][torch.float32]
    assert rep.worst(torch.float32) > rep.worst(torch.float64)  # float32 was really used
    assert "sim3" in str(rep) and "float32" in str(rep)


def test_module_is_cast_and_multiple_outputs():
    lin = torch.nn.Linear(3, 3, bias=False)

    class CloudStats(torch.nn.Module):
        def forward(self, pc):
            c = pc[..., :3].mean(-2)
            return c, pc[..., 3:].mean(-2)

    pc = torch.cat([_points(), torch.rand(32, 3, dtype=torch.float64)], -1)
    assert_equivariant(CloudStats(), pc, PointCloud(), (Point(), Invariant()), group="sim3")
    with pytest.raises(AssertionError):
        assert_equivariant(lin, _points(), Vector(), Vector(), group="so3")


def test_action_type_and_vacuous_output():
    def to_action(x):
        r = rotation_6d_to_matrix(torch.cat([x[1] - x[0], x[2] - x[0]]))
        return torch.cat([x[0], r[:, 0], r[:, 1], torch.ones(1, dtype=x.dtype)])

    assert_equivariant(to_action, _points(3), Point(), Action(), group="sim3")
    with pytest.raises(AssertionError, match="vacuous"):
        assert_equivariant(lambda x: torch.zeros_like(x), _points(), Point(), Vector())


def test_bad_arguments():
    with pytest.raises(ValueError, match="group"):
        assert_equivariant(lambda x: x, _points(), Point(), Point(), group="e3")
    with pytest.raises(ValueError, match="in_types"):
        assert_equivariant(lambda x: x, _points(), (Point(), Point()), Point())
    with pytest.raises(ValueError, match="tol"):
        assert_equivariant(lambda x: x, _points(), Point(), Point(), tol="loose")
