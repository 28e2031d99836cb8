"""Action chunks as vectors and scalars, and sampling them in the gripper's frame.

The equivariant families (``e3flow``, ``sdp``, ``equibot``) see an action chunk in its canonical
flat layout (``canon.py``): per step the n vectors first, then the scalars, e.g. the action's
``[position (3), x axis (3), y axis (3), finger (1)]``, shape ``(b, h, 3 n + k)``. This module
splits and joins that layout, rotates its vectors, maps world chunks to the normalized canonical
layout and back, and runs a sampler in the frame of the latest gripper orientation.

Why sample in the gripper frame: the sampler's state is ``Q^T x`` with ``Q`` (b, 3, 3) the
latest gripper orientation (Gram-Schmidt of its observed axes), and the network is rotated
around it. ``Q`` rotates with the scene and the Gaussian is isotropic, so the sampled
distribution is unchanged, and the same noise seed maps ``g·obs`` to ``g·action`` exactly
(DDPM's per-step noise and the sampler's per-component clipping act in that invariant frame).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from ...geometry import rotation_6d_to_matrix
from .canon import ACTION_COMPONENTS, Component, canonicalize, decanonicalize

__all__ = [
    "N_VEC",
    "Network",
    "ChunkSampler",
    "flat_chunk",
    "from_canonical",
    "initial_noise",
    "latest_gripper_frame",
    "rotate_chunk",
    "sample_in_frame",
    "to_canonical",
    "unflat_chunk",
]

N_VEC = 3  # position, x axis, y axis: the vectors of an action and of agent_pos alike
# a sampler's network: x (b, ...), t (b,) -> (b, ...) (noise / clean sample, or velocity)
Network = Callable[[Tensor, Tensor], Tensor]


def flat_chunk(vectors: Tensor, scalars: Tensor) -> Tensor:
    """Vectors (..., n, 3) and scalars (..., k) -> the flat layout (..., 3 n + k)."""
    return torch.cat([vectors.flatten(-2), scalars], dim=-1)


def unflat_chunk(x: Tensor, n_vec: int = N_VEC) -> tuple[Tensor, Tensor]:
    """The flat layout (..., 3 n + k) -> vectors (..., n, 3) and scalars (..., k)."""
    return x[..., : 3 * n_vec].unflatten(-1, (n_vec, 3)), x[..., 3 * n_vec :]


def rotate_chunk(x: Tensor, r: Tensor, n_vec: int = N_VEC) -> Tensor:
    """Rotate the vectors of a flat chunk x (b, h, 3 n + k) by r (b, 3, 3) (cast to x's
    dtype); the scalars are unchanged."""
    vec, sca = unflat_chunk(x, n_vec)
    return flat_chunk(torch.einsum("bij,bhkj->bhki", r.to(vec.dtype), vec), sca)


def latest_gripper_frame(agent_vectors: Tensor) -> Tensor:
    """Canonical agent vectors (b, t, 3, 3) = [position, x axis, y axis] per step -> the
    latest step's gripper orientation (b, 3, 3) (Gram-Schmidt of its x and y axes; it rotates
    with the scene)."""
    return rotation_6d_to_matrix(torch.cat([agent_vectors[:, -1, 1], agent_vectors[:, -1, 2]], -1))


def to_canonical(
    x: Tensor,
    table: tuple[Component, ...],
    normalizer: Any,
    key: str,
    centre: Tensor,
    scale: Tensor,
    dtype: torch.dtype,
) -> Tensor:
    """World-frame ``x`` (b, ..., D) (an action chunk (b, h, 10), agent_pos (b, t, 13)) ->
    its normalized canonical flat layout (b, ..., 3 n + k) in ``dtype``, with the centre
    (b, 3) and scale (b,) (canonicalised in float64 when the centre is, then cast)."""
    vec, sca = canonicalize(x, table, centre, scale)
    return normalizer.normalize(key, flat_chunk(vec, sca).to(dtype))


def from_canonical(
    x: Tensor,
    normalizer: Any,
    key: str,
    centre: Tensor,
    scale: Tensor,
    dim: int,
    table: tuple[Component, ...] = ACTION_COMPONENTS,
) -> Tensor:
    """Inverse of :func:`to_canonical` for a chunk: normalized canonical (b, h, 3 n + k) ->
    world frame (b, h, dim), in the wider of x's and the centre's dtypes (float64 centre: the
    centre is added back exactly)."""
    vec, sca = unflat_chunk(normalizer.unnormalize(key, x))
    return decanonicalize(vec, sca, table, dim, centre, scale)


def sample_in_frame(
    integrate: Callable[..., Tensor],
    network: Network,
    frame: Tensor,
    shape: tuple[int, ...],
    *,
    generator: torch.Generator | None,
    device: torch.device | str | None,
    dtype: torch.dtype,
) -> Tensor:
    """Run a sampler in the frame ``frame`` Q (b, 3, 3) and rotate the sample back.

    ``integrate(fn, shape, generator=, device=, dtype=)`` is a sampler's ``sample`` (DDPM /
    DDIM or the flow's integrator); ``network(x (b, h, D), t (b,)) -> (b, h, D)`` works on
    chunks in the canonical frame. The sampler's state is ``Q^T x``: it sees
    ``Q^T network(Q x_local, t)``. Returns ``Q x_local`` (b, h, D), canonical frame.
    """

    def local(x_local: Tensor, t: Tensor) -> Tensor:  # the network, rotated around Q
        return rotate_chunk(network(rotate_chunk(x_local, frame), t), frame.transpose(1, 2))

    x_local = integrate(local, shape, generator=generator, device=device, dtype=dtype)
    return rotate_chunk(x_local, frame)


def initial_noise(
    shape: tuple[int, ...],
    noise: Tensor | None,
    *,
    generator: torch.Generator | None,
    device: torch.device | str | None,
    dtype: torch.dtype,
    who: str,
) -> Tensor:
    """A sampler's starting state of ``shape``: a copy of ``noise`` (ValueError naming ``who``
    if its shape differs), or standard Gaussian noise drawn with ``generator``."""
    if noise is None:
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    if tuple(noise.shape) != tuple(shape):
        raise ValueError(f"{who}: noise shape {tuple(noise.shape)} != {shape=}")
    return noise.clone()


class ChunkSampler:
    """What the samplers share (``DiffusionSampler``, ``FlowSampler``): ``sample`` starts from
    ``noise`` (or fresh Gaussian noise of ``shape`` drawn with ``generator``) and runs the
    subclass's loop ``_run(fn, x, generator)``."""

    @torch.no_grad()
    def sample(
        self,
        fn: Network,
        shape: tuple[int, ...],
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """``fn(x (b, ...), t (b,)) -> (b, ...)`` (the network: noise / clean sample, or
        velocity; see the subclass's ``_run``) -> a sample of ``shape``. With the same noise
        (or generator state) the result is identical."""
        x = initial_noise(
            shape, noise, generator=generator, device=device, dtype=dtype,
            who=f"{type(self).__name__}.sample",
        )  # fmt: skip
        return self._run(fn, x, generator)

    def _run(self, fn: Network, x: Tensor, generator: torch.Generator | None) -> Tensor:
        raise NotImplementedError
