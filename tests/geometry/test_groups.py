import pytest
import torch
from hypothesis import given, settings

from equimanip.geometry import (
    SE3,
    SO3,
    Sim3,
    axis_angle_to_matrix,
    geodesic_angle,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quaternion_to_matrix,
    random_rotation_matrix,
    rotation_6d_to_matrix,
)
from equimanip.testing.strategies import group_elements, seeds

close = torch.testing.assert_close


def _gen(seed):
    return torch.Generator().manual_seed(seed)


@settings(max_examples=25, deadline=None)
@given(seed=seeds)
def test_rotation_conversions_round_trip(seed):
    r = random_rotation_matrix(64, generator=_gen(seed))
    close(quaternion_to_matrix(matrix_to_quaternion(r)), r, atol=1e-12, rtol=0)
    close(axis_angle_to_matrix(matrix_to_axis_angle(r)), r, atol=1e-10, rtol=0)
    close(rotation_6d_to_matrix(matrix_to_rotation_6d(r)), r, atol=1e-12, rtol=0)
    q = matrix_to_quaternion(r)
    assert (q[:, 0] >= 0).all()
    close(q.norm(dim=-1), torch.ones(64, dtype=torch.float64))


def test_rotations_are_proper_and_uniform_enough():
    r = random_rotation_matrix(4000, generator=_gen(0))
    close(
        r.transpose(-1, -2) @ r,
        torch.eye(3, dtype=torch.float64).expand(4000, 3, 3),
        atol=1e-12,
        rtol=0,
    )
    close(torch.linalg.det(r), torch.ones(4000, dtype=torch.float64))
    # Haar measure: E[R] = 0, and the rotation angle has density (1 - cos θ)/π, mean π/2 + 2/π
    assert r.mean(0).abs().max() < 0.05
    angle = geodesic_angle(torch.eye(3, dtype=torch.float64).expand_as(r), r)
    assert abs(angle.mean().item() - (torch.pi / 2 + 2 / torch.pi)) < 0.03


def test_axis_angle_small_and_pi():
    v = torch.tensor([[1e-9, 0, 0], [0, 0, torch.pi - 1e-7], [0.3, -0.2, 0.1]], dtype=torch.float64)
    r = axis_angle_to_matrix(v)
    close(axis_angle_to_matrix(matrix_to_axis_angle(r)), r, atol=1e-9, rtol=0)
    close(
        geodesic_angle(torch.eye(3, dtype=torch.float64).expand(3, 3, 3), r),
        v.norm(dim=-1),
        atol=1e-9,
        rtol=0,
    )


@settings(max_examples=30, deadline=None)
@given(g=group_elements("sim3"), h=group_elements("sim3"), seed=seeds)
def test_group_laws(g, h, seed):
    x = torch.randn(5, 3, generator=_gen(seed), dtype=torch.float64)
    close(g.compose(h).apply_points(x), g.apply_points(h.apply_points(x)))
    close(g.inverse().apply_points(g.apply_points(x)), x)
    ident = g @ g.inverse()
    close(ident.as_matrix(), torch.eye(4, dtype=torch.float64), atol=1e-12, rtol=0)
    close((g @ h).as_matrix(), g.as_matrix() @ h.as_matrix())
    close(Sim3.from_matrix(g.as_matrix()).as_matrix(), g.as_matrix())


@settings(max_examples=20, deadline=None)
@given(g=group_elements("sim3"), seed=seeds)
def test_actions_are_consistent(g, seed):
    gen = _gen(seed)
    pose = torch.eye(4, dtype=torch.float64).repeat(4, 1, 1)
    pose[:, :3, :3] = random_rotation_matrix(4, generator=gen)
    pose[:, :3, 3] = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    moved = g.apply_poses(pose)
    close(moved[:, :3, 3], g.apply_points(pose[:, :3, 3]))
    close(moved[:, :3, :3], g.rotation @ pose[:, :3, :3])
    # action and agent_pos layouts agree with the pose action
    action = torch.cat(
        [
            pose[:, :3, 3],
            matrix_to_rotation_6d(pose[:, :3, :3]),
            torch.ones(4, 1, dtype=torch.float64),
        ],
        -1,
    )
    ga = g.apply_action(action)
    close(ga[:, :3], moved[:, :3, 3])
    close(rotation_6d_to_matrix(ga[:, 3:9]), moved[:, :3, :3])
    agent = torch.cat(
        [
            pose[:, :3, 3],
            pose[:, :3, :3].reshape(4, 9),
            torch.full((4, 1), 0.3, dtype=torch.float64),
        ],
        -1,
    )
    gq = g.apply_agent_pos(agent)
    close(gq[:, 3:12].reshape(4, 3, 3), moved[:, :3, :3])
    close(gq[:, 12], agent[:, 12])
    # vectors scale, directions do not
    v = torch.randn(3, generator=gen, dtype=torch.float64)
    close(g.apply_vectors(v).norm(), g.scale * v.norm())
    close(g.apply_directions(v).norm(), v.norm())


def test_batched_elements_act_per_batch_index():
    g = Sim3.random(3, translation_range=1.0, scale_range=(0.5, 2.0), generator=_gen(1))
    pc = torch.randn(3, 10, 6, dtype=torch.float64)
    out = g.apply_point_cloud(pc)
    for i in range(3):
        close(out[i, :, :3], g[i].apply_points(pc[i, :, :3]))
    close(out[..., 3:], pc[..., 3:])


def test_subgroups_and_bad_input():
    assert isinstance(SO3.random(generator=_gen(0)) @ SO3.random(generator=_gen(1)), SO3)
    assert isinstance(SE3.random() @ SO3.random(), SE3)
    assert type(SE3.random() @ Sim3.random(scale_range=(0.5, 2))) is Sim3
    with pytest.raises(ValueError, match="scale"):
        Sim3.create(scale=0.0)
    with pytest.raises(ValueError, match="scale"):
        Sim3.create(scale=-2.0)
    with pytest.raises(ValueError, match="orthonormal"):
        Sim3.create(rotation=torch.eye(3, dtype=torch.float64) * 1.1)
    refl = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="reflection"):
        Sim3.create(rotation=refl)
    with pytest.raises(ValueError, match="last dim 3"):
        SE3.random().apply_points(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="batch shape"):
        Sim3.random(2).apply_points(torch.zeros(3, 5, 3))
    with pytest.raises(ValueError, match="scale_range"):
        Sim3.random(scale_range=(0.0, 1.0))
