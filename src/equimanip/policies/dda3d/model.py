"""DDA3D: a non-equivariant multi-task keyframe baseline in the style of 3D Diffuser Actor.

What EquAct is measured against: the same keyframe store, :class:`KeyframeDataset`, language
table and :class:`KeyframeController`, a network without rotation equivariance.

    point_cloud (b, 1, n, 3), point_rgb (b, 1, n, 3) (latest step, world)
        ──input subset, farthest points──> context points P (b, N, 3), colours (b, N, 3)
    tokens: scene  MLP(rgb) (b, N, dim) at P
            gripper MLP(rotation 9, opening 1) (b, 1, dim) at the gripper's position
    instruction ──LanguageTable──> tokens (b, L, D) ──Linear──> (b, L, dim), mask (b, L)
    context encoder: context_layers x [relative self-attention (3-D rotary), cross-attention
        to the instruction, MLP] over the N + 1 tokens
    opening logit (b,) <── Linear(the encoded gripper token)
    keyframe token at the noisy position x_p (b, 1, 3), features MLP(noisy state y (b, 1, 9))
        denoiser_layers x [relative cross-attention to the context, cross-attention to the
        instruction, MLP], each adaLN-modulated by the flow time
        ──Linear──> velocity (b, 1, 9) of the state y = [(x_p - gripper) / pos_scale, 6-D]
    keyframe (b, 1, 10) = [gripper + pos_scale y_p, Gram-Schmidt(y_r) (6-D), ±1], world frame

Training: rectified flow on y (components/flow.py; noise about the gripper for the position),
the velocity's MSE (rotation weighted by ``rot_loss_weight``), BCE for the finger command.

Symmetry: no absolute position reaches a feature; positions enter only through the rotary
codes, whose scores depend on differences, and the position is denoised relative to the
gripper. The keyframe of a translated scene is the translated keyframe (float64: to rounding;
float32: to the cast of the rotary codes). Rotations are the world's: a rotated scene is a new
scene (``equimanip check`` has no row for it).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...geometry import rotation_6d_to_matrix
from ...nn import farthest_point_sampling, fps_tie_rtol, gather_points
from ..base import Policy, register_policy
from ..components.embedding import sinusoidal_embedding
from ..components.fitting import as_float64, check_fit_cloud, fit_steps, fit_store
from ..components.flow import FlowSampler
from ..components.inputs import (
    PointCloudInputs,
    check_keyframe_action,
    check_point_cloud,
    observation,
)
from ..components.language import LanguageTable
from ..keyframe_controller import KeyframeController
from .attention import Positions, RotaryCode3D, TokenBlock
from .config import DDA3DConfig

__all__ = ["DDA3DPolicy"]


def _mlp(d_in: int, dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, dim), nn.GELU(), nn.Linear(dim, dim))


class DDA3DPolicy(PointCloudInputs, Policy):
    """See the module docstring; ``predict_action(obs, generator) -> (b, 1, 10)`` world frame."""

    config_class = DDA3DConfig
    dataset_kind = "keyframe"
    equivariance_group = None

    def __init__(self, config: DDA3DConfig) -> None:
        super().__init__(config)
        c = config
        self.language_table = LanguageTable(
            c.language.encoder, max_tokens=c.language.max_tokens, dim=c.language.learned_dim
        )
        self.lang_proj = nn.Linear(self.language_table.token_dim, c.dim)
        self.point_embed = _mlp(3, c.dim) if self.observes_rgb else None
        self.point_token = nn.Parameter(torch.zeros(c.dim)) if not self.observes_rgb else None
        self.gripper_embed = _mlp(10, c.dim)
        self.code = RotaryCode3D(c.dim // c.heads, c.min_wavelength, c.max_wavelength)
        self.context = nn.ModuleList(TokenBlock(c.dim, c.heads) for _ in range(c.context_layers))
        self.open_head = nn.Sequential(nn.LayerNorm(c.dim), nn.Linear(c.dim, 1))
        self.key_embed = _mlp(9, c.dim)
        self.time_embed = _mlp(c.dim, c.dim)
        self.denoiser = nn.ModuleList(
            TokenBlock(c.dim, c.heads, cond_dim=c.dim) for _ in range(c.denoiser_layers)
        )
        self.velocity_head = nn.Sequential(nn.LayerNorm(c.dim), nn.Linear(c.dim, 9))
        self.flow = FlowSampler(c.flow)
        # the training clouds' mean spread (the controller's scale: 1 on the training scenes)
        # and the position noise's scale (metres); NaN until fitted
        self.register_buffer("ref_spread", torch.tensor(float("nan"), dtype=torch.float64))
        self.register_buffer("pos_scale", torch.tensor(float("nan"), dtype=torch.float64))

    # ---------------------------------------------------------------- fitting and data
    def normalizer_layouts(self) -> dict[str, list[tuple[str, int]]]:
        return {}  # positions relative to the gripper, scaled by pos_scale; 6-D is bounded

    @property
    def fitted(self) -> bool:
        finite = bool(torch.isfinite(self.ref_spread)) and bool(torch.isfinite(self.pos_scale))
        return finite and self.language_table.fitted

    @torch.no_grad()
    def fit_normalizer(self, data: Any) -> None:
        """The reference spread, the position scale (unless the config fixes it) and the
        language table, from a :class:`~equimanip.data.KeyframeDataset` or a store."""
        c = self.config
        store = fit_store(data, c.obs_keys, c.name)
        dataset = data if hasattr(data, "pairs") else self.make_dataset(store)
        pc = store["point_cloud"]
        pc = as_float64(pc[fit_steps(len(pc))])
        check_fit_cloud(pc, c.name)
        if pc.shape[1] < c.n_points:
            raise ValueError(self._too_few(pc.shape[1], "the dataset's 'point_cloud'"))
        _, spread = check_point_cloud(pc[..., :3], 0)
        s, k = dataset.pairs[:, 0], dataset.pairs[:, 1]
        moves = (
            np.asarray(store["action"][k[:, None]])[:, 0, :3]
            - np.asarray(store["agent_pos"][s[:, None]])[:, 0, :3]
        )
        scale = c.pos_scale or float(np.sqrt(np.mean(np.square(moves))))
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(
                f"policy {c.name!r}: the keyframes' distance from the gripper is {scale!r} m; "
                "set pos_scale > 0"
            )
        self.language_table.fit(tuple(dataset.vocabulary))
        self.ref_spread.fill_(float(spread.mean()))
        self.pos_scale.fill_(scale)

    def make_dataset(self, store: Any, episodes: Any = None) -> Any:
        """A :class:`~equimanip.data.KeyframeDataset` (ids in this policy's vocabulary once
        fitted)."""
        from equimanip.data import KeyframeDataset

        table = self.language_table
        return KeyframeDataset(
            store,
            obs_keys=self.config.obs_keys,
            episodes=episodes,
            vocabulary=table.vocabulary if table.fitted else None,
            needed_by=f"policy {self.config.name!r}",
        )

    # ---------------------------------------------------------------- inputs
    def _get(self, obs: Mapping[str, Any], key: str, b: int | None, width: int | None) -> Tensor:
        """The latest step (b, ...) of observation ``key``, checked."""
        hint = " (equimanip collect --point-rgb)" if key == "point_rgb" else ""
        x = observation(obs, key, self.config.name, n_steps=1, b=b, width=width, hint=hint)
        return x[:, -1]

    def _too_few(self, n: int, what: str) -> str:
        return (
            f"{what} has n={n} points, fewer than the n_points={self.config.n_points} context "
            f"points of policy {self.config.name!r} (collect with more points, or set n_points "
            "lower)"
        )

    def _check_fitted(self) -> None:
        if torch.compiler.is_compiling():  # the trainer checks eagerly first
            return
        if not self.fitted:
            raise ValueError(
                f"policy {self.config.name!r}: normalizer statistic for key 'point_cloud' (the "
                "reference spread, the position scale; and the language table) is missing: call "
                "policy.fit_normalizer(dataset) first"
            )

    def _read_obs(self, obs: Mapping[str, Any]) -> dict[str, Tensor]:
        """Every observation checked -> context points (b, N, 3) float64 world, their colours
        (b, N, 3) or None, agent_pos (b, 13)."""
        c = self.config
        pc = self._get(obs, "point_cloud", None, None)
        b, n = pc.shape[:2]
        if pc.ndim != 3 or pc.shape[-1] < 3:
            raise ValueError(
                f"observation 'point_cloud' must be (b, 1, n, 3[+k]); got {tuple(pc.shape)}"
            )
        if n < c.n_points:
            raise ValueError(self._too_few(n, "observation 'point_cloud'"))
        check_point_cloud(pc[..., :3], 0, name="point_cloud")
        idx = self._input_indices(b, n, pc.device)
        xyz = gather_points(pc[..., :3].to(torch.float64), idx)
        fps = farthest_point_sampling(xyz, c.n_points, tie_rtol=fps_tie_rtol(pc.dtype))
        out = {"xyz": gather_points(xyz, fps), "rgb": None}
        if self.observes_rgb:
            rgb = self._get(obs, "point_rgb", b, 3)
            if rgb.shape[1] != n:
                raise ValueError(
                    f"observation 'point_rgb' must have point_cloud's n={n} points; got "
                    f"{tuple(rgb.shape)}"
                )
            out["rgb"] = gather_points(gather_points(rgb, idx), fps)
        out["agent"] = self._get(obs, "agent_pos", b, 13)
        return out

    # ---------------------------------------------------------------- network
    def encode(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """Observations -> the encoded context tokens (b, N + 1, dim) (gripper first) with
        their positions, the instruction tokens and mask, the gripper position (b, 3)
        float64 and the opening logit (b,)."""
        o = self._read_obs(obs)
        self._check_fitted()
        dtype = self.param_dtype
        tokens, mask = self.language_table.lookup(obs)
        if tokens.shape[0] != o["xyz"].shape[0]:
            raise ValueError(
                f"the batch has {tokens.shape[0]} instructions for {o['xyz'].shape[0]} observations"
            )
        lang = self.lang_proj(tokens.to(dtype))
        agent = o["agent"]
        grip_pos = agent[:, :3].to(torch.float64)
        b, n = o["xyz"].shape[:2]
        if self.point_embed is not None:
            points = self.point_embed(o["rgb"].to(dtype))
        else:
            points = self.point_token.expand(b, n, -1)
        gripper = self.gripper_embed(agent[:, 3:13].to(dtype))[:, None]
        x = torch.cat([gripper, points], dim=1)  # (b, N + 1, dim)
        pos = self._positions(torch.cat([grip_pos[:, None], o["xyz"]], dim=1), grip_pos)
        for block in self.context:
            x = block(x, pos, None, None, lang, mask)
        open_logit = self.open_head(x[:, 0])[:, 0]
        return {"x": x, "pos": pos, "lang": lang, "mask": mask, "grip": grip_pos,
                "open_logit": open_logit}  # fmt: skip

    def _positions(self, xyz: Tensor, grip: Tensor) -> Positions:
        """World points (b, n, 3) float64 -> their rotary codes and their positions about the
        gripper (b, 3) in units of pos_scale."""
        rel = (xyz - grip[:, None]) / self.pos_scale
        return Positions(self.code(xyz, self.param_dtype), rel.to(self.param_dtype))

    def velocity(self, enc: Mapping[str, Any], y: Tensor, tau: Tensor) -> Tensor:
        """The state's velocity (b, 1, 9) at y (b, 1, 9) and flow time tau (b,)."""
        c, dtype = self.config, self.param_dtype
        pos = enc["grip"][:, None] + self.pos_scale * y[..., :3].to(torch.float64)
        q = self.key_embed(y.to(dtype))  # its place about the gripper and its 6-D rotation
        cond = self.time_embed(sinusoidal_embedding(1000.0 * tau.to(dtype), c.dim))
        here = self._positions(pos, enc["grip"])
        for block in self.denoiser:
            q = block(q, here, enc["x"], enc["pos"], enc["lang"], enc["mask"], cond)
        return self.velocity_head(q)

    def _state(self, enc: Mapping[str, Any], a: Tensor) -> Tensor:
        """Keyframe (b, 10) -> the flow's state (b, 1, 9): position about the gripper over
        pos_scale, 6-D rotation."""
        rel = (a[:, :3].to(torch.float64) - enc["grip"]) / self.pos_scale
        return torch.cat([rel.to(self.param_dtype), a[:, 3:9].to(self.param_dtype)], -1)[:, None]

    # ---------------------------------------------------------------- policy API
    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        a = check_keyframe_action(batch)
        enc = self.encode(batch)
        y_tau, target, tau = self.flow.noise(self._state(enc, a))
        v = self.velocity(enc, y_tau, tau)
        loss_p = F.mse_loss(v[..., :3], target[..., :3])
        loss_r = F.mse_loss(v[..., 3:], target[..., 3:])
        close = (a[:, 9] > 0).to(enc["open_logit"].dtype)
        loss_o = F.binary_cross_entropy_with_logits(enc["open_logit"], close)
        loss = loss_p + self.config.rot_loss_weight * loss_r + loss_o
        hit = ((enc["open_logit"] > 0).to(close.dtype) == close).to(close.dtype).mean()
        metrics = dict(loss=loss, loss_pos=loss_p, loss_rot=loss_r, loss_open=loss_o,
                       open_acc=hit)  # fmt: skip
        return loss, {k: v.detach() for k, v in metrics.items()}

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> Tensor:
        enc = self.encode(obs)
        b, dtype = enc["grip"].shape[0], self.param_dtype
        y = self.flow.sample(
            lambda x, tau: self.velocity(enc, x, tau),
            (b, 1, 9),
            generator=generator,
            device=enc["grip"].device,
            dtype=dtype,
        )[:, 0]
        position = enc["grip"] + self.pos_scale * y[:, :3].to(torch.float64)
        rot = rotation_6d_to_matrix(y[:, 3:].to(torch.float64))
        finger = torch.where(enc["open_logit"] > 0, 1.0, -1.0).to(torch.float64)
        action = torch.cat([position, rot[..., 0], rot[..., 1], finger[:, None]], dim=-1)
        pc = obs.get("obs/point_cloud", obs.get("point_cloud"))
        return action[:, None].to(torch.promote_types(dtype, pc.dtype))

    def scene_scale(self, batch: Mapping[str, Any]) -> Tensor:
        """(b,) float64: the latest cloud's spread over the training clouds' (the controller's
        lengths; the network itself is not scale-invariant)."""
        pc = batch.get("obs/point_cloud", batch.get("point_cloud"))
        if pc is None:
            raise ValueError(f"scene_scale needs 'point_cloud'; got {sorted(batch)}")
        self._check_fitted()
        pc = torch.as_tensor(pc)
        _, spread = check_point_cloud(pc.reshape(-1, *pc.shape[-2:])[..., :3], 0)
        return spread.reshape(pc.shape[0], -1)[:, -1] / self.ref_spread

    def make_controller(self, seed: int = 0) -> KeyframeController:
        return KeyframeController(
            self,
            generator=torch.Generator().manual_seed(seed),
            max_keyframes=self.config.max_keyframes,
        )


register_policy("dda3d")(DDA3DConfig, DDA3DPolicy)
