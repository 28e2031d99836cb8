"""EquAct's field networks: invariant Q-values of translation, rotation and opening.

Translation (three levels, coarse to fine). Candidates (b, q, 3) canonical:
    level 1: points of the cloud (farthest-point samples of the EPTU's first level, TCP first);
    levels 2, 3: a cubic lattice ``centre + F u``, u on an n x n x n grid of half-width h, F the
    scene frame (the gripper's rotation), centred on the previous level's winner.
Each candidate is a destination of a graph-attention block (lmax 1) over its k nearest cloud
points, on the EPTU features cut to l <= 1; its l = 0 output -> MLP -> one score, and its l = 1
rows (x, y, z: D_1(R) = R) -> one linear combination over channels -> an offset vector (b, q, 3)
that refines the last level's winner (beyond the paper; zero at init). Scores are invariant,
offsets rotate with the scene; the candidate sets move with the scene (cloud points; lattices in
the frame F), so the argmax of the transformed scene is the transformed argmax.

Rotation and opening. A block (lmax ``rot_lmax``) at the chosen position gives SH features
(b, M_r, c): c signals on S2. ``SphericalConv`` maps them to one function on SO(3) (Fourier
coefficients (b, K)), which is evaluated on the rotated HEALPix grid ``B G_i``,
``B = F G_0^T`` (so ``G_0`` maps to F itself: keeping the gripper's rotation is a candidate):
``q(B G_i) = sum_l <D_l(B)^T F_l, D_l(G_i)>`` (one (K,) transform per sample, then one matmul
with the fixed (r, K) table of the grid). Rotating the scene by R maps F -> R F and the
coefficients to ``D_l(R) F_l``, so every grid score is unchanged: exact. The opening is the
block's l = 0 output -> MLP -> one logit (invariant).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ...geometry import axis_angle_to_matrix
from ...nn import GraphAttentionBlock, SphericalConv
from ...reps import healpix_so3_grid, so3_num_coeffs, wigner_D_blocks, wigner_D_flat

__all__ = ["RotationField", "TranslationField", "grid_cell_angle", "lattice"]


def lattice(n: int, half_width: float, dtype=torch.float64, device=None) -> Tensor:
    """(n**3, 3) offsets of a cubic lattice with n points per axis over [-h, h]; n odd puts
    offset 0 at index n**3 // 2."""
    t = torch.linspace(-half_width, half_width, n, dtype=dtype, device=device)
    return torch.stack(torch.meshgrid(t, t, t, indexing="ij"), dim=-1).reshape(-1, 3)


def grid_cell_angle(level: int) -> float:
    """Approximate spacing (radians) of the HEALPix SO(3) grid at ``level``: ~1.05 / nside."""
    return math.sqrt(math.pi / 3.0) / 2**level


def _mlp(c: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c, c), nn.SiLU(), nn.Linear(c, 1))


class TranslationField(nn.Module):
    """Scores of translation candidates (module docstring): ONE block for every level (the
    candidate's l = 0 query says which), so the teacher-forced levels of training, whose
    candidates are known up front, run as one call; a readout MLP per level.

    forward(levels, xyz (b, S0, 3), feat (b, S0, >=4, c_src), cands [(b, q_l, 3)], cond (b, d))
        -> scores [(b, q_l)] invariant and offsets [(b, q_l, 3)] (canonical m, rotate with the
        scene), one per level in ``levels`` (0-based).
    """

    levels = 3

    def __init__(
        self, *, c_src: int, channels: int, k: int, heads: int, n_rbf: int, r_max: float,
        cond_dim: int, film: str = "ifilm",
    ) -> None:  # fmt: skip
        super().__init__()
        self.c_src, self.channels = c_src, channels
        self.block = GraphAttentionBlock(
            1, 1, c_src, channels, channels, heads=heads, k=k, n_rbf=n_rbf, r_max=r_max,
            cond_dim=cond_dim, ffn_activation="gate", film=film,
        )  # fmt: skip
        self.query = nn.Parameter(torch.randn(self.levels, channels))  # l = 0 of a candidate
        self.readout = nn.ModuleList(_mlp(channels) for _ in range(self.levels))
        self.offset = nn.Parameter(torch.zeros(channels))  # l = 1 channels -> one vector

    def forward(
        self, levels: list[int], xyz: Tensor, feat: Tensor, cands: list[Tensor], cond: Tensor
    ) -> tuple[list[Tensor], list[Tensor]]:
        b, sizes = xyz.shape[0], [c.shape[1] for c in cands]
        query = torch.cat(
            [self.query[lv].expand(b, q, -1) for lv, q in zip(levels, sizes)], dim=1
        )  # (b, Q, c)
        dst = torch.cat(
            [query[:, :, None], query.new_zeros(b, query.shape[1], 3, self.channels)], 2
        )
        out = self.block(xyz, feat[..., :4, :], torch.cat(cands, dim=1), dst, cond=cond)
        parts = out[..., 0, :].split(sizes, dim=1)  # l = 0 of each level's candidates
        scores = [self.readout[lv](h).squeeze(-1) for lv, h in zip(levels, parts)]
        offsets = (out[..., 1:, :] @ self.offset).split(sizes, dim=1)  # (b, q_l, 3) each
        return scores, list(offsets)


class RotationField(nn.Module):
    """Rotation scores on the HEALPix grid and the opening logit at one position (module
    docstring).

    forward(xyz (b, S0, 3), feat (b, S0, M_src, c_src), pos (b, 1, 3), cond (b, d))
        -> SO(3) coefficients (b, K), opening logit (b,);
    grid_scores(coeffs, frame (b, 3, 3)) -> (b, r) at ``grid_rotations(frame)``;
    scores_at(coeffs, rotations (b, j, 3, 3)) -> (b, j) exactly at any rotations.
    """

    def __init__(
        self, *, c_src: int, lmax_src: int, lmax: int, mmax: int, channels: int, k: int,
        heads: int, n_rbf: int, r_max: float, cond_dim: int, grid_level: int,
        ffn_activation: str = "gate", film: str = "ifilm",
    ) -> None:  # fmt: skip
        super().__init__()
        self.lmax, self.lmax_src, self.channels = lmax, lmax_src, channels
        self.block = GraphAttentionBlock(
            lmax, mmax, c_src, channels, channels, heads=heads, k=k, n_rbf=n_rbf, r_max=r_max,
            cond_dim=cond_dim, ffn_activation=ffn_activation, film=film,
        )  # fmt: skip
        self.query = nn.Parameter(torch.randn(channels))
        self.sconv = SphericalConv(lmax, channels, 1, grid_level)
        self.open_head = _mlp(channels)
        self.grid_level = grid_level
        self.num_coeffs = so3_num_coeffs(lmax)
        # the grid and its Wigner-D table, float64 masters (a cast re-derives the buffers)
        rot, _ = healpix_so3_grid(grid_level, torch.float64)
        self._grid64 = rot  # (r, 3, 3)
        self._table64 = wigner_D_flat(lmax, rot)  # (r, K)
        dt = torch.get_default_dtype()
        self.register_buffer("grid", rot.to(dt), persistent=False)
        self.register_buffer("table", self._table64.to(dt), persistent=False)

    def _apply(self, fn, recurse=True):  # keep float64 precision across .to(float64)
        super()._apply(fn, recurse)
        for name, master in (("grid", self._grid64), ("table", self._table64)):
            buf = getattr(self, name)
            setattr(self, name, master.to(buf.device, buf.dtype))
        return self

    @property
    def grid_size(self) -> int:
        return self._grid64.shape[0]

    def grid_offset(self, frame: Tensor) -> Tensor:
        """``B = frame G_0^T`` (b, 3, 3): the grid rotated so that index 0 is ``frame``."""
        g0 = self._grid64[0].to(frame.device, frame.dtype)
        return frame @ g0.T

    def grid_rotations(self, frame: Tensor, index: Tensor | None = None) -> Tensor:
        """The candidates ``B G_i`` (b, r, 3, 3), or at ``index`` (b, ...) -> (b, ..., 3, 3);
        float64."""
        b_rot = self.grid_offset(frame.to(torch.float64))
        grid = self._grid64.to(frame.device)
        if index is None:
            return b_rot[:, None] @ grid
        return b_rot.reshape(b_rot.shape[0], *[1] * (index.ndim - 1), 3, 3) @ grid[index]

    def forward(
        self, xyz: Tensor, feat: Tensor, pos: Tensor, cond: Tensor
    ) -> tuple[Tensor, Tensor]:
        b, m_src = feat.shape[0], (self.lmax_src + 1) ** 2
        m = (self.lmax + 1) ** 2
        src = feat[..., :m, :] if m <= m_src else torch.cat(
            [feat, feat.new_zeros(*feat.shape[:2], m - m_src, feat.shape[-1])], dim=-2
        )  # fmt: skip
        dst = feat.new_zeros(b, pos.shape[1], m, self.channels)
        dst[:, :, 0] = self.query
        out = self.block(xyz, src, pos, dst, cond=cond)[:, 0]  # (b, M, c)
        coeffs = self.sconv(out)[..., 0]  # (b, K)
        return coeffs, self.open_head(out[:, 0]).squeeze(-1)

    def _local_coeffs(self, coeffs: Tensor, b_rot: Tensor) -> Tensor:
        """Coefficients of ``R -> q(B R)``: ``D_l(B)^T F_l`` per degree, (b, K)."""
        blocks, i = [], 0
        for l, d in enumerate(wigner_D_blocks(self.lmax, b_rot.to(coeffs.dtype))):
            n = 2 * l + 1
            f = coeffs[:, i : i + n * n].unflatten(-1, (n, n))  # (b, n, n)
            blocks.append((d.transpose(-1, -2) @ f).flatten(-2))
            i += n * n
        return torch.cat(blocks, dim=-1)

    def grid_scores(self, coeffs: Tensor, frame: Tensor) -> Tensor:
        """Scores (b, r) of the candidates ``grid_rotations(frame)``; invariant."""
        local = self._local_coeffs(coeffs, self.grid_offset(frame))
        return local @ self.table.to(coeffs.dtype).T

    def scores_at(self, coeffs: Tensor, rotations: Tensor) -> Tensor:
        """Exact scores (b, j) at per-sample rotations (b, j, 3, 3) (world frame)."""
        d = wigner_D_flat(self.lmax, rotations.to(coeffs.dtype))  # (b, j, K)
        return (d * coeffs[:, None]).sum(-1)

    def grid_angles(self, frame: Tensor, target: Tensor) -> Tensor:
        """Geodesic angles (b, r) between the candidates and ``target`` (b, 3, 3)."""
        m = self.grid_offset(frame).transpose(-1, -2) @ target  # (b, 3, 3): B^T R*
        tr = (self.grid.to(m.dtype).flatten(1) @ m.flatten(1).T).T  # (b, r): tr(G_i^T M)
        return torch.arccos(((tr - 1.0) / 2.0).clamp(-1.0, 1.0))

    def refine(self, coeffs: Tensor, starts: Tensor, steps: int) -> Tensor:
        """Local search from each of ``starts`` (b, s, 3, 3) (e.g. the best grid cells):
        ``steps`` rounds over the 27 rotations ``R exp(w u)``, u in {-1, 0, 1}^3 (body frame;
        u = 0 first, so a score never drops), w halving from half the grid spacing; the best
        refined rotation by exact score -> (b, 3, 3). Rotating the scene rotates every
        candidate with it (right-multiplied offsets) and leaves every score unchanged, so the
        choice is equivariant."""
        b, n_start = starts.shape[:2]
        u = lattice(3, 1.0, starts.dtype, starts.device)  # (27, 3)
        u = torch.cat([u[13:14], u[:13], u[14:]])  # u = 0 first: ties keep the current one
        best = starts.reshape(b, n_start, 1, 3, 3)
        w = 0.5 * grid_cell_angle(self.grid_level)
        for _ in range(steps):
            cand = best @ axis_angle_to_matrix(w * u)  # (b, s, 27, 3, 3)
            score = self.scores_at(coeffs, cand.flatten(1, 2)).unflatten(1, (n_start, 27))
            i = score.argmax(dim=2)  # (b, s)
            best = cand.gather(2, i[..., None, None, None].expand(b, n_start, 1, 3, 3))
            w *= 0.5
        best = best[:, :, 0]  # (b, s, 3, 3)
        pick = self.scores_at(coeffs, best).argmax(dim=1)  # (b,)
        return best[torch.arange(b, device=best.device), pick]
