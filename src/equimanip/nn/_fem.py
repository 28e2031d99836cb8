"""E3Flow's feature enhancement module (FEM): invariant image features enter type 0 only."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..reps import SHLayout
from ._linear import _check_pos_int, check_sh_features
from ._points import check_finite


class FeatureEnhancement(nn.Module):
    """E3Flow's FEM: ``y_0 = x_0 + sigmoid(g) * u``, ``[g, u] = MLP([x_0, z])``; ``y_l = x_l``
    for l >= 1 (the same values, bit for bit).

    The paper says only that FEM injects the (non-equivariant) image features into the type-0
    channels and leaves types >= 1 unchanged; the internals are this choice: a two-layer MLP
    (Linear, SiLU, Linear) over the concatenated type-0 channels and image vector gives a gate
    ``g`` and an update ``u`` per channel, added residually. The MLP's last layer starts at zero,
    so FEM starts as the identity and the image's contribution is learned. Since ``x_0`` and
    ``z`` are invariant (the wrist camera moves with the scene), ``y`` is exactly equivariant.

    x: ``(..., (lmax+1)**2, channels)`` SH features; image: ``(..., image_dim)`` (e.g. the image
    encoder's output), whose leading dims broadcast to x's leading dims (for x ``(b, n, M, c)``
    pass ``(b, 1, d)`` or ``(b, n, d)``). Output: x's shape.
    """

    def __init__(self, lmax: int, channels: int, image_dim: int, hidden: int | None = None):
        super().__init__()
        _check_pos_int("channels", channels)
        _check_pos_int("image_dim", image_dim)
        hidden = hidden or max(channels, image_dim)
        _check_pos_int("hidden", hidden)
        self.lmax, self.channels, self.image_dim = lmax, channels, image_dim
        self.rep_in = self.rep_out = SHLayout(lmax, channels)
        self.mlp = nn.Sequential(
            nn.Linear(channels + image_dim, hidden), nn.SiLU(), nn.Linear(hidden, 2 * channels)
        )
        nn.init.zeros_(self.mlp[-1].weight)  # identity at initialisation
        nn.init.zeros_(self.mlp[-1].bias)

    def extra_repr(self) -> str:
        return f"{self.rep_in}, image_dim={self.image_dim}"

    def forward(self, x: Tensor, image: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        lead = x.shape[:-2]
        if not isinstance(image, Tensor) or image.ndim < 1 or image.shape[-1] != self.image_dim:
            shape = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
            raise ValueError(f"image must have shape (..., {self.image_dim}), got {shape}")
        try:
            image = image.expand(*lead, self.image_dim)
        except RuntimeError:
            raise ValueError(
                f"image's leading dims {tuple(image.shape[:-1])} do not broadcast to x's "
                f"{tuple(lead)}"
            ) from None
        check_finite("image", image)
        x0 = x[..., 0, :]  # (..., c) invariant
        gate, update = self.mlp(torch.cat([x0, image.to(x.dtype)], dim=-1)).chunk(2, dim=-1)
        y0 = x0 + torch.sigmoid(gate) * update
        return torch.cat([y0.unsqueeze(-2), x[..., 1:, :]], dim=-2)
