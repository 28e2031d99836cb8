"""Group elements (SO3 ⊂ SE3 ⊂ Sim3), their actions, and rotation conversions (torch; numpy
counterparts and farthest point sampling for numpy arrays in ``_numpy``)."""

from ._groups import SE3, SO3, Sim3
from ._numpy import (
    axis_angle_to_matrix_np,
    farthest_point_sampling_np,
    quat_xyzw_to_matrix,
    rotation_6d_to_matrix_np,
)
from ._rotations import (
    axis_angle_to_matrix,
    check_rotation_matrix,
    geodesic_angle,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quaternion_to_matrix,
    random_rotation_matrix,
    rotation_6d_to_matrix,
    skew,
)

__all__ = [
    "SE3",
    "SO3",
    "Sim3",
    "axis_angle_to_matrix",
    "axis_angle_to_matrix_np",
    "check_rotation_matrix",
    "farthest_point_sampling_np",
    "geodesic_angle",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "matrix_to_rotation_6d",
    "quat_xyzw_to_matrix",
    "quaternion_to_matrix",
    "random_rotation_matrix",
    "rotation_6d_to_matrix",
    "rotation_6d_to_matrix_np",
    "skew",
]
