"""equimanip.reps: real spherical harmonics, Wigner-D, SH layout, SO(3)/S2 grids and transforms.

Basis and layout conventions: docs/conventions.md.
"""

from ._fourier import (
    S2Grid,
    SO3Grid,
    so3_degree_of_coeff,
    so3_evaluate,
    so3_num_coeffs,
    wigner_D_flat,
)
from ._grids import (
    euler_zyz_to_matrix,
    fejer_first,
    gauss_legendre,
    healpix_s2_grid,
    healpix_so3_grid,
    healpix_so3_grid_size,
    nearest_rotation_index,
    s2_direction,
    s2_product_grid,
    so3_product_grid,
)
from ._layout import (
    ScalarLayout,
    SHLayout,
    SO3FourierLayout,
    degree_of_row,
    num_sh,
    order_of_row,
    sh_slice,
)
from ._sh import spherical_harmonics
from ._wigner import fibonacci_sphere, wigner_D, wigner_D_blocks, wigner_D_l

__all__ = [
    "S2Grid",
    "SHLayout",
    "SO3FourierLayout",
    "SO3Grid",
    "ScalarLayout",
    "degree_of_row",
    "euler_zyz_to_matrix",
    "fejer_first",
    "fibonacci_sphere",
    "gauss_legendre",
    "healpix_s2_grid",
    "healpix_so3_grid",
    "healpix_so3_grid_size",
    "nearest_rotation_index",
    "num_sh",
    "order_of_row",
    "s2_direction",
    "s2_product_grid",
    "sh_slice",
    "so3_degree_of_coeff",
    "so3_evaluate",
    "so3_num_coeffs",
    "so3_product_grid",
    "spherical_harmonics",
    "wigner_D",
    "wigner_D_blocks",
    "wigner_D_flat",
    "wigner_D_l",
]
