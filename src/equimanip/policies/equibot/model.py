"""EquiBot (Yang et al., CoRL 2024): a SIM(3)-equivariant diffusion policy.

    point clouds (b, t, n, 3) ──SIM3Encoder──> centroid c, scale σ (latest frame),
     [+ gripper pose, gravity as context]      vector latents Z (b, F·(L+K), 3) (K keypoints),
                                               invariant z
    agent_pos (b, t, 13) ──canonicalise (c, σ)──> vectors (b, t, 3, 3), finger (b, t)
    gravity (b, t, 3) (optional obs key) ──> unit "down" direction of the latest step (b, 1, 3)
    cond_vec = [Z, agent vectors, gravity] (rotate with the scene)
    cond     = [step embedding, z, finger, VNInvariant(cond_vec)]   (invariant)
    noisy canonical action (b, h, 10) ──VecConditionalUnet1d(cond, cond_vec)──> noise
    sampled canonical action ──decanonicalise (c, σ)──> world action (b, h, 10)

Everything between canonicalisation and decanonicalisation sees only centred, scale-normalised
quantities, so SO(3) equivariance of the layers gives SIM(3) equivariance of the policy.

Sampling is run in the frame of the latest gripper orientation ``Q`` (Gram-Schmidt of the
observed gripper axes; ``components.chunks.sample_in_frame``): the sampler's state is
``Q^T x`` and the denoiser is rotated around it. Since ``Q`` rotates with the scene and the
Gaussian is isotropic, the sampled distribution is unchanged, and the SAME noise seed maps
``g·obs`` to ``g·action`` exactly (also with the sampler's per-component clipping, which acts
in that invariant frame).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...nn import VNInvariant
from ..base import Policy, register_policy
from ..components import DiffusionSampler, SinusoidalEmbedding, chunks, fitting
from ..components.canon import (
    ACTION_COMPONENTS,
    AGENT_POS_COMPONENTS,
    canonicalize,
    normalizer_layout,
    vectors_of_kind,
)
from ..components.inputs import PointCloudInputs, check_point_cloud, observation, unit_gravity
from .config import EquiBotConfig
from .encoder import SIM3Encoder
from .unet import VecConditionalUnet1d

__all__ = ["EquiBotPolicy"]

AGENT_KEY = "agent_pos_canonical"
ACTION_KEY = "action_canonical"
_N_AGENT_VEC = sum(c.is_vector for c in AGENT_POS_COMPONENTS)  # 3
_N_AGENT_SCA = len(AGENT_POS_COMPONENTS) - _N_AGENT_VEC  # 1
_N_ACT_VEC = sum(c.is_vector for c in ACTION_COMPONENTS)  # 3
_N_ACT_SCA = len(ACTION_COMPONENTS) - _N_ACT_VEC  # 1


class EquiBotPolicy(PointCloudInputs, Policy):
    """See the module docstring; ``predict_action`` returns (b, horizon, 10), world frame."""

    config_class = EquiBotConfig
    equivariance_group = "sim3"

    def __init__(self, config: EquiBotConfig) -> None:
        super().__init__(config)
        c = config
        n_context = (
            _N_AGENT_VEC + int(self.observes_gravity) if c.encoder_context else 0
        )  # gripper position, its axes, gravity
        self.encoder = SIM3Encoder(
            hidden=c.encoder_hidden,
            latent=c.encoder_latent,
            layers=c.encoder_layers,
            k=c.knn_k,
            pooling=c.encoder_pooling,
            group=c.group,
            keypoints=c.encoder_keypoints,
            context=n_context,
            point_features=3 if self.observes_rgb else 0,
        )
        frames = c.n_obs_steps if c.encode_all_frames else 1
        n_cond_vec = (
            frames * self.encoder.vector_dim
            + c.n_obs_steps * _N_AGENT_VEC
            + int(self.observes_gravity)
        )
        self.cond_readout = VNInvariant(n_cond_vec, frame=3)
        e = c.step_embed_dim
        self.step_embedding = SinusoidalEmbedding(e)
        self.step_mlp = nn.Sequential(nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e))
        cond_dim = (
            e + frames * self.encoder.invariant_dim + c.n_obs_steps * _N_AGENT_SCA + 3 * n_cond_vec
        )
        self.unet = VecConditionalUnet1d(
            vec_in=_N_ACT_VEC,
            scalar_in=_N_ACT_SCA,
            cond_dim=cond_dim,
            cond_vec=n_cond_vec,
            widths=c.widths,
            scalar_widths=c.unet_scalar_widths,
            kernel=c.kernel_size,
        )
        self.sampler = DiffusionSampler(c.scheduler)

    # ---------------------------------------------------------------- normalisation
    def normalizer_layouts(self) -> dict[str, list[tuple[str, int]]]:
        return {
            AGENT_KEY: normalizer_layout(AGENT_POS_COMPONENTS),
            ACTION_KEY: normalizer_layout(ACTION_COMPONENTS),
        }

    @torch.no_grad()
    def fit_normalizer(self, data: Any) -> None:
        """Fit the encoder's reference size and the canonical statistics.

        ``data``: a dataset (``.store``), a store, or ``{key: array}`` with ``point_cloud``
        (T, n, 3+), ``agent_pos`` (T, 13) and ``action`` (T, 10) per frame (leading dims are
        flattened). Each frame is canonicalised with its own cloud's centroid and scale; the
        positions' isotropic scale is then widened by ``config.position_margin``.
        """
        keys = ("point_cloud", "agent_pos", "action")
        store = fitting.fit_store(data, keys, "equibot")
        arrays = {k: fitting.as_float64(store[k]) for k in keys}
        for k, width in (("agent_pos", 13), ("action", self.config.action_dim)):
            fitting.check_fit_width(arrays[k], k, width, "equibot", leading=True)
        pc = arrays["point_cloud"]
        fitting.check_fit_cloud(pc, "equibot", leading=True)
        pc = self._subsample(pc.reshape(-1, *pc.shape[-2:])[..., :3])
        agent = arrays["agent_pos"].reshape(-1, 13)
        action = arrays["action"].reshape(-1, 10)
        if not pc.shape[0] == agent.shape[0] == action.shape[0]:
            raise ValueError(
                f"fit_normalizer: point_cloud, agent_pos and action need the same "
                f"number of frames; got {pc.shape[0]}, {agent.shape[0]}, "
                f"{action.shape[0]}"
            )
        sel = torch.from_numpy(fitting.fit_steps(pc.shape[0], float32_grid=True))
        pc, agent, action = pc[sel], agent[sel], action[sel]
        self.encoder.fit_reference(pc)
        centroid, spread = check_point_cloud(pc, self.config.knn_k)
        scale = self.encoder.scale_of(spread)
        flat = {
            AGENT_KEY: chunks.flat_chunk(
                *canonicalize(agent, AGENT_POS_COMPONENTS, centroid, scale)
            ),
            ACTION_KEY: chunks.flat_chunk(
                *canonicalize(action, ACTION_COMPONENTS, centroid, scale)
            ),
        }
        fitting.fit_canonical_normalizer(self.normalizer, flat, self.config.position_margin)

    # ---------------------------------------------------------------- conditioning
    def _obs(
        self, obs: Mapping[str, Tensor]
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """-> point cloud (b, t, n, 3), agent_pos (b, t, 13), unit gravity (b, 1, 3) or None,
        point colours (b, t, n, 3) or None (``inputs.observation`` checks each key)."""
        c = self.config

        def get(key: str, b: int | None = None, **kw: Any) -> Tensor:
            return observation(obs, key, "equibot", n_steps=c.n_obs_steps, b=b, **kw)

        pc = get("point_cloud", finite=False)  # checked on the points the encoder reads
        if pc.ndim != 4 or pc.shape[-1] < 3:
            raise ValueError(
                f"observation 'point_cloud' must be (b, t, n, 3[+k]); got {tuple(pc.shape)}"
            )
        b = pc.shape[0]
        agent = get("agent_pos", b)
        if agent.ndim != 3 or agent.shape[-1] != 13:
            raise ValueError(
                f"observation 'agent_pos' must be (b, t, 13); got {tuple(agent.shape)}"
            )
        dtype = self.encoder.edge.weight.dtype
        gravity = rgb = None
        if self.observes_gravity:  # a direction: canonicalisation leaves it unchanged
            g = get("gravity", b)
            if g.ndim != 3 or g.shape[-1] != 3:
                raise ValueError(f"observation 'gravity' must be (b, t, 3); got {tuple(g.shape)}")
            gravity = unit_gravity(g[:, -1:].to(dtype))  # (b, 1, 3)
        if self.observes_rgb:
            x = get("point_rgb", b, hint=" (collect the demonstrations with --point-rgb)")
            if tuple(x.shape) != (*pc.shape[:3], 3):
                raise ValueError(
                    f"observation 'point_rgb' must be (b, t, n, 3) like point_cloud's "
                    f"{tuple(pc.shape[:3])}; got {tuple(x.shape)}"
                )
            rgb = x.to(dtype)
        # positions keep the caller's dtype: they are centred in float64 before the network
        return pc[..., :3], agent, gravity, rgb

    def condition(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Observations (world frame) -> centroid (b, 3), scale (b,), frame Q (b, 3, 3) and the
        U-Net conditions ``cond`` (b, d) (invariant) and ``cond_vec`` (b, e, 3) (equivariant)."""
        pc, agent, gravity, rgb = self._obs(obs)
        pc = self._subsample(pc)
        b, t, n, _ = pc.shape
        # validate every frame before any network runs (shape, NaN, n < k + 1, zero spread)
        check_point_cloud(pc.reshape(b * t, n, 3), self.config.knn_k, name="point_cloud")
        frames = pc if self.config.encode_all_frames else pc[:, -1:]
        f = frames.shape[1]
        inputs = {}
        if rgb is not None:  # the same evenly spaced points as the cloud's
            inputs["features"] = self._subsample(rgb)[:, -f:].reshape(b * f, n, 3)
        if self.encoder.context:  # each encoded frame's gripper pose (+ gravity), world frame
            grip = agent[:, -f:].reshape(b * f, 13)
            dirs = [vectors_of_kind(grip, AGENT_POS_COMPONENTS, "direction")]
            if gravity is not None:
                dirs.append(gravity.expand(b, f, 3).reshape(b * f, 1, 3))
            inputs["positions"] = vectors_of_kind(grip, AGENT_POS_COMPONENTS, "position")
            inputs["directions"] = torch.cat(dirs, dim=1)
        enc = self.encoder(frames.reshape(b * f, n, 3), **inputs)
        centroid = enc.centroid.reshape(b, f, 3)[:, -1]  # the latest frame canonicalises
        scale = enc.scale.reshape(b, f)[:, -1]
        dtype = self.encoder.edge.weight.dtype  # canonicalised in float64, then cast
        prop = chunks.to_canonical(
            agent, AGENT_POS_COMPONENTS, self.normalizer, AGENT_KEY, centroid, scale, dtype
        )
        vec, sca = chunks.unflat_chunk(prop, _N_AGENT_VEC)
        vectors = [enc.equivariant.reshape(b, -1, 3), vec.reshape(b, -1, 3)]
        cond_vec = torch.cat(vectors + ([gravity] if gravity is not None else []), dim=1)
        cond = torch.cat(
            [enc.invariant.reshape(b, -1), sca.reshape(b, -1), self.cond_readout(cond_vec)], dim=-1
        )
        return {
            "centroid": centroid,
            "scale": scale,
            "frame": chunks.latest_gripper_frame(vec),
            "cond": cond,
            "cond_vec": cond_vec,
        }

    def denoise(self, x: Tensor, timesteps: Tensor, cond: Tensor, cond_vec: Tensor) -> Tensor:
        """Noise prediction in the canonical frame: x (b, h, 10) normalized canonical action,
        timesteps (b,) -> (b, h, 10). SO(3)-equivariant in (x's vectors, cond_vec)."""
        vec, sca = chunks.unflat_chunk(x, _N_ACT_VEC)  # (b, h, 3, 3), (b, h, 1)
        emb = self.step_mlp(self.step_embedding(timesteps).to(cond.dtype))
        v, s = self.unet(
            vec.permute(0, 2, 3, 1), sca.transpose(1, 2), torch.cat([emb, cond], dim=-1), cond_vec
        )
        return chunks.flat_chunk(v.permute(0, 3, 1, 2), s.transpose(1, 2))

    def predict_noise(self, obs: Mapping[str, Tensor], x: Tensor, timesteps: Tensor) -> Tensor:
        """Observations (world) + noisy normalized canonical action (b, h, 10) -> noise."""
        cnd = self.condition(obs)
        return self.denoise(x, timesteps, cnd["cond"], cnd["cond_vec"])

    # ---------------------------------------------------------------- policy API
    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        a = self.raw_action(batch)  # world: canonicalised in float64
        cnd = self.condition(batch)
        x0 = self._canonical_action(a, cnd)
        noisy, target, t = self.sampler.noise(x0)
        pred = self.denoise(noisy, t, cnd["cond"], cnd["cond_vec"])
        loss = F.mse_loss(pred, target)
        return loss, {"loss": loss.detach()}

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        cnd = self.condition(obs)
        cond, cond_vec = cnd["cond"], cnd["cond_vec"]
        shape = (cond.shape[0], self.config.horizon, self.config.action_dim)
        x0 = chunks.sample_in_frame(  # in the gripper frame, rotated back
            self.sampler.sample,
            lambda x, t: self.denoise(x, t, cond, cond_vec),
            cnd["frame"],
            shape,
            generator=generator,
            device=cond.device,
            dtype=cond.dtype,
        )
        world = chunks.from_canonical(  # float64: the centroid is added back exactly
            x0, self.normalizer, ACTION_KEY, cnd["centroid"], cnd["scale"], self.config.action_dim
        )
        return world.to(torch.promote_types(cond.dtype, self._point_cloud(obs).dtype))

    # ---------------------------------------------------------------- helpers
    def _canonical_action(self, a: Tensor, cnd: Mapping[str, Tensor]) -> Tensor:
        """World action (b, h, 10) -> normalized canonical action (b, h, 10)."""
        dtype = self.encoder.edge.weight.dtype
        centroid, scale = cnd["centroid"], cnd["scale"]
        return chunks.to_canonical(
            a, ACTION_COMPONENTS, self.normalizer, ACTION_KEY, centroid, scale, dtype
        )

    @staticmethod
    def _point_cloud(obs: Mapping[str, Tensor]) -> Tensor:
        return obs.get("obs/point_cloud", obs.get("point_cloud"))


register_policy("equibot")(EquiBotConfig, EquiBotPolicy)
