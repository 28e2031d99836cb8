"""E3Flow (CVPR 2026) and SDP, its baseline: SH point encoder -> SDTU -> flow / diffusion.

    point_cloud (b, t, n, 3) ── latest frame, evenly spaced input_points ────┐
    agent_pos (b, t, 13): gripper position c (latest) -> centre (float64)    │
    scale σ = spread of the latest cloud / ref_size (fitted)                  │
    canonical points (x - c) / σ (float64) ──SHPointEncoder──> (b, M, cond_channels) at c
    canonical proprio (positions / σ, axes, finger) + gravity ──pack_sh──> (b, M, n_prop)
    [e3flow] wrist_rgb (b, t, H, W, 3) ──ImageEncoder──> (b, t·d) ──FEM (type 0 only)──┐
    cond_sh = EquivariantLinear([encoder, proprio]) (b, M, cond_channels) <─────────────┘
    noisy canonical action (b, h, 10) ──pack_sh──> (b, h, M, 3)
        ──SDTU(cond_sh, time embedding on l = 0)──> velocity (e3flow) / noise (sdp)
    sampled canonical action ──decanonicalise (c, σ), float64──> world action (b, h, 10)

Canonical action per step: position (x - c) / σ (l = 1), the two rotation axes (l = 1), the
finger command (l = 0); the normaliser divides the positions by ONE isotropic scale, leaves
the axes and maps the finger to [-1, 1] (``canon.normalizer_layout``). Everything between the
centring and the decanonicalisation sees only quantities that rotate with the scene (or are
invariant: colours, finger, the wrist image, whose camera rides on the gripper), so the
layers' SO(3) equivariance gives SIM(3) equivariance of the policy.

Sampling runs in the frame of the latest gripper orientation ``Q`` (Gram-Schmidt of its
observed axes; ``components.chunks.sample_in_frame``): the sampler's state is ``Q^T x``
(the l = 1 rows of the SH noise rotated by D_1(Q^T) = Q^T), the network is rotated around
it. ``Q`` rotates with the scene and the Gaussian is isotropic, so the distribution is
unchanged and the same seed maps ``g·obs`` to ``g·action`` exactly (DDPM's per-step noise and
per-component clipping included).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...nn import (
    EquivariantLinear,
    FeatureEnhancement,
    gather_points,
)
from ..base import Policy, register_policy
from ..components import (
    DiffusionSampler,
    FlowSampler,
    ImageEncoder,
    SinusoidalEmbedding,
)
from ..components.canon import (
    ACTION_COMPONENTS,
    AGENT_POS_COMPONENTS,
    canonicalize,
    normalizer_layout,
)
from ..components.chunks import (
    N_VEC,
    flat_chunk,
    from_canonical,
    latest_gripper_frame,
    sample_in_frame,
    to_canonical,
    unflat_chunk,
)
from ..components.fitting import (
    as_float64,
    check_fit_cloud,
    check_fit_width,
    fit_canonical_normalizer,
    fit_steps,
    fit_store,
)
from ..components.inputs import (
    PointCloudInputs,
    check_finite,
    check_point_cloud,
    observation,
    unit_gravity,
)
from .config import GRIPPER_AXES, E3FlowConfig, SDPConfig, SphericalPolicyConfig
from .encoder import SHPointEncoder, pack_sh
from .unet import SHConditionalUnet1d

__all__ = ["E3FlowPolicy", "SDPPolicy", "SphericalPolicy"]

AGENT_KEY = "agent_pos_canonical"
ACTION_KEY = "action_canonical"
WRIST_HINT = (
    "record it with `equimanip collect` (its --wrist-rgb option, on by default; a store made "
    "with --no-wrist-rgb lacks it), or use a policy without the image branch (--policy sdp)"
)


def _seen_vectors(vec: Tensor, gripper_axes: str) -> Tensor:
    """Canonical proprio vectors (b, t, 3, 3) = [position, x axis, y axis] -> the ones the
    network observes: all of them ("xy"), or [position, x × y] ("approach": the gripper's
    pointing direction, an l = 1 vector under rotations, without its roll)."""
    if gripper_axes == "xy":
        return vec
    approach = torch.linalg.cross(vec[..., 1, :], vec[..., 2, :], dim=-1)
    return torch.stack([vec[..., 0, :], approach], dim=-2)


class SphericalPolicy(PointCloudInputs, Policy):
    """What e3flow and sdp share: input checks, the canonical frame, the encoder, the U-Net.

    Subclasses set ``time_scale`` (the time embedding's input is ``time_scale * t``) and the
    generative ``head``: a sampler with ``noise(a) -> (noisy, target, t)`` for training and
    ``sample(fn, shape, ...)`` for inference (``FlowSampler`` or ``DiffusionSampler``).
    """

    config_class = SphericalPolicyConfig
    equivariance_group = "sim3"
    head: FlowSampler | DiffusionSampler
    time_scale: ClassVar[float] = 1.0

    def __init__(self, config: SphericalPolicyConfig) -> None:
        super().__init__(config)
        c = config
        self.observes_image = "wrist_rgb" in c.obs_keys
        n_axes = GRIPPER_AXES[c.gripper_axes]
        self.encoder = SHPointEncoder(
            lmax=c.lmax,
            channels=c.encoder_channels,
            samples=c.encoder_samples,
            out_channels=c.cond_channels,
            k=c.knn_k,
            heads=c.heads,
            n_rbf=c.n_rbf,
            r_max=c.r_max,
            activation=c.activation,
            point_features=3 if self.observes_rgb else 0,
            # gripper x, y (or approach) axes, unless encoder_gripper_axes=False; gravity
            context_vectors=n_axes * int(c.encoder_gripper_axes) + int(self.observes_gravity),
            context_scalars=1,  # finger opening
            keypoints=c.encoder_keypoints,
        )
        # reference size of the scene (mean cloud spread at fit; NaN until fitted), saved
        self.register_buffer("ref_size", torch.tensor(float("nan"), dtype=torch.float64))
        # proprio of every observed step as SH channels: positions + axes (+ gravity), fingers
        n_prop = max(c.n_obs_steps * (1 + n_axes) + int(self.observes_gravity), c.n_obs_steps)
        cond_in = c.cond_channels + n_prop
        self.image_encoder: ImageEncoder | None = None
        self.fem: FeatureEnhancement | None = None
        if self.observes_image:
            image = c.image  # type: ignore[attr-defined]
            self.image_encoder = ImageEncoder(image, key="wrist_rgb")
            hidden = c.fem_hidden or None  # type: ignore[attr-defined]
            self.fem = FeatureEnhancement(c.lmax, cond_in, c.n_obs_steps * image.out_dim, hidden)
        self.cond_mix = EquivariantLinear(c.lmax, cond_in, c.cond_channels)
        e = c.time_embed_dim
        self.time_embedding = SinusoidalEmbedding(e)
        self.time_mlp = nn.Sequential(nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e))
        self.unet = SHConditionalUnet1d(
            c.lmax,
            N_VEC,
            N_VEC,
            c.unet_widths,
            cond_channels=c.cond_channels,
            cond_dim=e,
            kernel_size=c.kernel_size,
            act=c.activation,
        )

    # ---------------------------------------------------------------- normalisation
    def normalizer_layouts(self) -> dict[str, list[tuple[str, int]]]:
        return {
            AGENT_KEY: normalizer_layout(AGENT_POS_COMPONENTS),
            ACTION_KEY: normalizer_layout(ACTION_COMPONENTS),
        }

    @property
    def fitted(self) -> bool:
        return bool(torch.isfinite(self.ref_size))

    @torch.no_grad()
    def fit_normalizer(self, data: Any) -> None:
        """Fit the reference size and the canonical statistics from the training windows.

        ``data``: a dataset (``.store``), a store, or ``{key: array}`` with ``point_cloud``
        (T, n, 3+), ``agent_pos`` (T, 13), ``action`` (T, 10) and optionally
        ``episode_ends`` (E,) (default: one episode). At most 4096 evenly spaced steps t are
        used; each is the latest observation of a window: its cloud gives σ_t, its gripper
        the centre, and the actions t - (n_obs_steps - 1) .. + horizon - 1 (clamped to the
        episode, as the dataset pads) and the observed proprio are canonicalised with them.
        """
        c = self.config
        store = fit_store(data, ("point_cloud", "agent_pos", "action"), c.name)
        n_steps = len(store["action"])
        ends = getattr(store, "episode_ends", None)
        if ends is None and isinstance(store, Mapping):
            ends = store.get("episode_ends")
        ends = np.asarray([n_steps] if ends is None else ends, dtype=np.int64).reshape(-1)
        if ends.size == 0 or ends[0] <= 0 or ends[-1] != n_steps or np.any(np.diff(ends) <= 0):
            raise ValueError(
                f"fit_normalizer: episode_ends {ends.tolist()[:8]} must increase and end at the "
                f"{n_steps} steps of 'action'"
            )
        steps = fit_steps(n_steps)
        episode = np.searchsorted(ends, steps, side="right")
        first = np.concatenate([[0], ends[:-1]])[episode]
        last = ends[episode] - 1
        lag = c.n_obs_steps - 1
        offsets = np.arange(-lag, c.horizon - lag)
        act_idx = np.clip(steps[:, None] + offsets, first[:, None], last[:, None])  # (F, h)
        obs_idx = np.clip(steps[:, None] + np.arange(-lag, 1), first[:, None], last[:, None])

        lengths = {k: len(store[k]) for k in ("point_cloud", "agent_pos", "action")}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"fit_normalizer: the keys' numbers of steps differ: {lengths}")
        pc = as_float64(store["point_cloud"][steps])
        agent = as_float64(store["agent_pos"])
        action = as_float64(store["action"])
        for k, x, width in (("agent_pos", agent, 13), ("action", action, c.action_dim)):
            check_fit_width(x, k, width, c.name)
        check_fit_cloud(pc, c.name)
        check_finite(agent, "agent_pos")
        check_finite(action, "action")
        pc = self._subsample(pc[..., :3])
        self._check_n_points(pc.shape[1])
        _, spread = check_point_cloud(pc, 0, name="point_cloud")  # NaN, degenerate frames
        ref_size = spread.mean()
        scale = spread / ref_size
        centre = agent[steps, :3]
        t_idx, o_idx = torch.from_numpy(act_idx), torch.from_numpy(obs_idx)
        flat = {
            ACTION_KEY: flat_chunk(*canonicalize(action[t_idx], ACTION_COMPONENTS, centre, scale)),
            AGENT_KEY: flat_chunk(*canonicalize(agent[o_idx], AGENT_POS_COMPONENTS, centre, scale)),
        }
        fit_canonical_normalizer(self.normalizer, flat, c.position_margin)
        self.ref_size.fill_(float(ref_size))  # last: a failed fit leaves the policy unfitted

    def make_dataset(self, store: Any, episodes: Any = None) -> Any:
        """As :meth:`Policy.make_dataset`; a store without ``wrist_rgb`` for a policy that
        observes it raises ValueError naming the key and the ``collect`` option."""
        if self.observes_image and "wrist_rgb" not in getattr(store, "store", store):
            raise ValueError(
                f"policy {self.config.name!r} observes 'wrist_rgb' (the wrist camera), which the "
                f"store lacks: {WRIST_HINT}"
            )
        return super().make_dataset(store, episodes)

    # ---------------------------------------------------------------- input checks
    def _get(self, obs: Mapping[str, Tensor], key: str, b: int | None) -> Tensor:
        """Observation ``key`` (b, n_obs_steps, ...) checked (``inputs.observation``)."""
        hint = f" ({WRIST_HINT})" if key == "wrist_rgb" else ""
        return observation(
            obs, key, self.config.name, n_steps=self.config.n_obs_steps, b=b, hint=hint,
            integer_ok=key == "wrist_rgb",
        )  # fmt: skip

    def _read_obs(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor | None]:
        """Check every observation before any network runs -> the latest cloud (b, m, 3)
        (evenly spaced points), its spread (b,) float64, agent_pos (b, t, 13), unit gravity
        (b, 1, 3) or None, point colours (b, m, 3) or None, wrist images or None."""
        pc = self._get(obs, "point_cloud", None)
        b = pc.shape[0]
        if pc.ndim != 4 or pc.shape[-1] < 3:
            raise ValueError(
                f"observation 'point_cloud' must be (b, t, n, 3[+k]); got {tuple(pc.shape)}"
            )
        agent = self._get(obs, "agent_pos", b)
        if agent.ndim != 3 or agent.shape[-1] != 13:
            raise ValueError(
                f"observation 'agent_pos' must be (b, t, 13); got {tuple(agent.shape)}"
            )
        idx = self._input_indices(pc.shape[0], pc.shape[2], pc.device)  # (b, m)
        latest = gather_points(pc[:, -1, :, :3], idx)  # (b, m, 3) in the caller's dtype
        self._check_n_points(latest.shape[1])
        _, spread = check_point_cloud(latest, 0, name="point_cloud")  # float64
        out: dict[str, Tensor | None] = {
            "points": latest,
            "spread": spread,
            "agent": agent,
            "gravity": None,
            "rgb": None,
            "wrist": None,
        }
        if self.observes_gravity:
            g = self._get(obs, "gravity", b)
            if g.ndim != 3 or g.shape[-1] != 3:
                raise ValueError(f"observation 'gravity' must be (b, t, 3); got {tuple(g.shape)}")
            out["gravity"] = unit_gravity(g[:, -1:].to(torch.float64))  # (b, 1, 3) "down"
        if self.observes_rgb:
            rgb = self._get(obs, "point_rgb", b)
            if tuple(rgb.shape) != (*pc.shape[:3], 3):
                raise ValueError(
                    f"observation 'point_rgb' must be (b, t, n, 3) like point_cloud's "
                    f"{tuple(pc.shape[:3])}; got {tuple(rgb.shape)}"
                )
            out["rgb"] = gather_points(rgb[:, -1], idx)
        if self.observes_image:
            images = self._get(obs, "wrist_rgb", b)
            self.image_encoder.check(images)  # shape, dtype, range: named 'wrist_rgb'
            out["wrist"] = images
        return out

    def _check_n_points(self, n: int) -> None:
        need = self.config.encoder_samples[0]
        if n < need:
            raise ValueError(
                f"observation 'point_cloud' has n={n} points, fewer than the {need} that policy "
                f"{self.config.name!r} samples at its first level (encoder_samples[0])"
            )

    # ---------------------------------------------------------------- conditioning
    def condition(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """Observations (world frame) -> centre c (b, 3) and scale σ (b,) (float64), the
        gripper frame Q (b, 3, 3) and the SH condition ``cond_sh`` (b, M, cond_channels).
        ``generator`` draws the image's random crop (the image encoder in training mode)."""
        o = self._read_obs(obs)
        if not torch.compiler.is_compiling() and not self.fitted:
            raise ValueError(
                "normalizer statistic for key 'point_cloud' (the reference size ref_size) is "
                "missing: call policy.fit_normalizer(dataset) first"
            )
        c, dtype = self.config, self.param_dtype
        agent = o["agent"]
        centre = agent[:, -1, :3].to(torch.float64)  # the latest gripper position
        scale = o["spread"] / self.ref_size.to(torch.float64)  # (b,) dimensionless
        # centre and scale in float64; coordinates stay float64 through FPS / kNN / edges
        points = (o["points"].to(torch.float64) - centre[:, None]) / scale[:, None, None]
        prop = to_canonical(
            agent, AGENT_POS_COMPONENTS, self.normalizer, AGENT_KEY, centre, scale, dtype
        )
        vec, sca = unflat_chunk(prop)
        gravity = [] if o["gravity"] is None else [o["gravity"].to(dtype)]
        seen = _seen_vectors(vec, c.gripper_axes)  # (b, t, 1 + axes, 3)
        axes = [seen[:, -1, 1:]] if c.encoder_gripper_axes else []
        context = torch.cat([*axes, *gravity], dim=1) if axes or gravity else None  # (b, v, 3)
        enc = self.encoder(points, o["rgb"], context, sca[:, -1])  # (b, M, cond_channels)
        prop = pack_sh(torch.cat([seen.flatten(1, 2), *gravity], dim=1), sca.flatten(1), c.lmax)
        cond_sh = torch.cat([enc, prop], dim=-1)  # (b, M, cond_channels + n_prop)
        if self.observes_image:
            image = self.image_encoder(o["wrist"], generator=generator)  # (b, t, d)
            cond_sh = self.fem(cond_sh, image.flatten(1))  # type 0 only
        return {
            "centre": centre,
            "scale": scale,
            "frame": latest_gripper_frame(vec),
            "cond_sh": self.cond_mix(cond_sh),
        }

    def network(self, x: Tensor, t: Tensor, cond_sh: Tensor) -> Tensor:
        """The U-Net on a normalized canonical chunk: x (b, h, 10), t (b,) flow time in [0, 1]
        (e3flow) or diffusion step (sdp), cond_sh (b, M, c) -> velocity / noise (b, h, 10).
        SO(3)-equivariant in (x's vectors, cond_sh)."""
        emb = self.time_mlp(self.time_embedding(t * self.time_scale).to(cond_sh.dtype))
        vec, sca = unflat_chunk(x)
        y = self.unet(pack_sh(vec, sca, self.config.lmax), cond_sh, emb)  # (b, h, M, 3)
        return flat_chunk(y[..., 1:4, :].transpose(-1, -2), y[..., 0, :1])

    def network_output(self, obs: Mapping[str, Tensor], x: Tensor, t: Tensor) -> Tensor:
        """Observations (world) + noisy normalized canonical chunk (b, h, 10) -> the U-Net's
        output (b, h, 10) (the denoiser / velocity network the equivariance tests check)."""
        return self.network(x, t, self.condition(obs)["cond_sh"])

    # ---------------------------------------------------------------- shared head plumbing
    def _canonical_action(self, a: Tensor, cnd: Mapping[str, Tensor]) -> Tensor:
        """World action (b, h, 10) -> normalized canonical action (b, h, 10)."""
        return to_canonical(
            a, ACTION_COMPONENTS, self.normalizer, ACTION_KEY, cnd["centre"], cnd["scale"],
            self.param_dtype,
        )  # fmt: skip

    def _loss_inputs(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """A training batch -> the normalized canonical chunks (b·K, h, 10) and their SH
        condition (b·K, M, c), K = ``noise_draws`` copies of each (the condition computed once)."""
        raw = self.raw_action(batch)  # checked before any network runs
        cnd = self.condition(batch)
        a = self._canonical_action(raw, cnd)
        k = self.config.noise_draws
        if k == 1:
            return a, cnd["cond_sh"]
        return a.repeat(k, 1, 1), cnd["cond_sh"].repeat(k, 1, 1)

    # ---------------------------------------------------------------- policy API
    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """MSE of the U-Net's output to the head's target (velocity or noise)."""
        a, cond_sh = self._loss_inputs(batch)
        noisy, target, t = self.head.noise(a)
        loss = F.mse_loss(self.network(noisy, t, cond_sh), target)
        return loss, {"loss": loss.detach()}

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        """Run the head's sampler in the gripper frame (``chunks.sample_in_frame``) and map
        the sample back to the world (float64 decanonicalisation) -> (b, horizon, 10). The
        wrist image gets its centred crop in either mode: the random crop is a training
        augmentation, and the chunk depends only on the observations and the generator."""
        images = self.image_encoder
        was_training = images is not None and images.training
        if was_training:
            images.eval()
        try:
            cnd = self.condition(obs, generator)
        finally:
            if was_training:
                images.train()
        cond_sh = cnd["cond_sh"]
        shape = (cond_sh.shape[0], self.config.horizon, self.config.action_dim)
        x = sample_in_frame(
            self.head.sample,
            lambda x, t: self.network(x, t, cond_sh),
            cnd["frame"],
            shape,
            generator=generator,
            device=cond_sh.device,
            dtype=cond_sh.dtype,
        )
        world = from_canonical(
            x, self.normalizer, ACTION_KEY, cnd["centre"], cnd["scale"], self.config.action_dim
        )
        pc = obs.get("obs/point_cloud", obs.get("point_cloud"))  # checked by condition()
        return world.to(torch.promote_types(cond_sh.dtype, pc.dtype))


class E3FlowPolicy(SphericalPolicy):
    """E3Flow: rectified flow, ``x_tau = (1 - tau) eps + tau a``, velocity target ``a - eps``,
    10 Euler steps; ``predict_action`` returns (b, horizon, 10), world frame."""

    config_class = E3FlowConfig
    time_scale = 1000.0  # tau in [0, 1] spread over the sinusoidal embedding's periods

    def __init__(self, config: E3FlowConfig) -> None:
        super().__init__(config)
        self.head = FlowSampler(config.flow)


class SDPPolicy(SphericalPolicy):
    """SDP: the same encoder and U-Net, DDPM / DDIM (epsilon) through ``DiffusionSampler``."""

    config_class = SDPConfig

    def __init__(self, config: SDPConfig) -> None:
        super().__init__(config)
        self.head = DiffusionSampler(config.scheduler)


register_policy("e3flow")(E3FlowConfig, E3FlowPolicy)
register_policy("sdp")(SDPConfig, SDPPolicy)
