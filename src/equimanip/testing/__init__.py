"""Public test helpers: `assert_equivariant`, tensor types, tolerances, hypothesis strategies."""

from ._equivariance import (
    EquivarianceReport,
    assert_equivariant,
    equivariance_error,
    random_group_elements,
)
from ._tolerances import TOLERANCES, tolerance
from ._types import (
    SH,
    Action,
    AgentPos,
    Custom,
    Direction,
    Invariant,
    Point,
    PointCloud,
    Pose,
    Rotation,
    TensorType,
    Vector,
    VectorFeature,
)

__all__ = [
    "SH",
    "TOLERANCES",
    "Action",
    "AgentPos",
    "Custom",
    "Direction",
    "EquivarianceReport",
    "Invariant",
    "Point",
    "PointCloud",
    "Pose",
    "Rotation",
    "TensorType",
    "Vector",
    "VectorFeature",
    "assert_equivariant",
    "equivariance_error",
    "random_group_elements",
    "tolerance",
]
