"""Group elements (SO3 ⊂ SE3 ⊂ Sim3), their actions, and rotation conversions."""

from ._groups import SE3, SO3, Sim3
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
    "check_rotation_matrix",
    "geodesic_angle",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "matrix_to_rotation_6d",
    "quaternion_to_matrix",
    "random_rotation_matrix",
    "rotation_6d_to_matrix",
    "skew",
]
