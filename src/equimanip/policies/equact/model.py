"""EquAct (ICLR 2026): a multi-task, language-conditioned, SE(3)/SIM(3)-equivariant keyframe
policy: implicit Q-functions over the next keyframe's translation, rotation and opening.

    instruction ──LanguageTable (ids / strings)──LanguageConditioner──> cond (b, d) invariant
    point_cloud, agent_pos, gravity, point_rgb (latest step, world)
        ──SceneEmbedding──> canonical points (b, S0, 3) (centre c, scale σ: float64),
                            l <= 1 inputs (b, S0, 4, c_in)                  (embed.py)
        ──EPTU(cond)──> features (b, S0, M, C0)                             (eptu.py)
    translation: 3 levels of candidates (cloud points, then lattices in the gripper frame),
        invariant scores -> argmax -> position p
    rotation / opening at p: SphericalConv -> scores on the HEALPix grid in the gripper frame
        (+ local refinement), opening logit                                (fields.py)
    keyframe (b, 1, 10) = [c + σ p, B G_i* (6-D), ±1], world frame, float64 where the
        observations are

Training: cross-entropy to the candidate nearest the true keyframe position at each level
(levels 2 and 3 centred on the previous level's nearest candidate: teacher forcing), the
soft-label KL divergence over the grid (a Gaussian over the geodesic distance to the true
rotation, at the true position), and BCE for the finger command (close: +1).

Equivariance: the network sees canonical coordinates ``(x - c) / σ`` only; its layers are
SO(3)-equivariant and its scores invariant; the candidate sets are built from the scene (cloud
points, the gripper frame F, σ), so the predicted keyframe of ``g·obs`` is ``g·keyframe`` for
any similarity g (float32 networks: to float32 rounding of the scores and of the offset; the
positions and rotations themselves are formed in float64). ``grid_frame="world"`` puts the
lattices and the grid on the world axes instead: the ablation that is not equivariant.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ...envs import COLORS
from ...geometry import rotation_6d_to_matrix
from ...nn import farthest_point_sampling, gather_points
from ..base import Policy, register_policy
from ..components.augment import augment_rotations
from ..components.fitting import as_float64, check_fit_cloud, fit_steps, fit_store
from ..components.inputs import (
    PointCloudInputs,
    check_keyframe_action,
    check_point_cloud,
    observation,
    unit_gravity,
)
from ..components.language import build_language
from ..keyframe_controller import KeyframeController
from .colour_swaps import ColourSwaps, closed_vocabulary
from .config import EquActConfig
from .embed import Scene, SceneEmbedding
from .eptu import EPTU
from .fields import RotationField, TranslationField, lattice

__all__ = ["EquActPolicy"]


class EquActPolicy(PointCloudInputs, Policy):
    """See the module docstring; ``predict_action(obs) -> (b, 1, 10)`` world frame (the
    generator is not used: the argmax is deterministic)."""

    config_class = EquActConfig
    dataset_kind = "keyframe"
    equivariance_group = "sim3"

    def __init__(self, config: EquActConfig) -> None:
        super().__init__(config)
        c = config
        self.language_table, self.language = build_language(c.language)
        d = c.language.out_dim
        self.embedding = SceneEmbedding(
            n_points=c.n_points,
            crop_radius=c.crop_radius,
            virtual_points=c.virtual_points,
            virtual_spacing=c.virtual_spacing,
            gravity=self.observes_gravity,
            rgb=self.observes_rgb,
            grid_frame=c.grid_frame,
            world_axes=c.world_axes,
        )
        # the instruction's colours and widths (beyond the paper; see EquActConfig)
        k = c.colour_queries
        self.colour_query = torch.nn.Linear(d, 4 * k) if k else None
        self.colour_swaps = ColourSwaps(COLORS) if c.colour_swaps else None
        self.eptu = EPTU(
            c_in=self.embedding.c_in + k,
            lmax=c.lmax,
            mmax=c.mmax,
            channels=c.channels,
            samples=c.samples,
            k=c.knn_k,
            heads=c.heads,
            n_rbf=c.n_rbf,
            r_max=c.r_max,
            cond_dim=d,
            ffn_activation=c.ffn_activation,
            upsample_k=c.upsample_k,
            film=c.film,
        )
        c0 = c.channels[0]
        common = dict(c_src=c0, heads=c.heads, n_rbf=c.n_rbf, cond_dim=d, film=c.film)
        self.translation = TranslationField(
            channels=c.trans_channels, k=c.trans_k, r_max=c.trans_r_max, **common
        )
        self.rotation = RotationField(
            lmax_src=c.lmax,
            lmax=c.rot_lmax,
            mmax=c.rot_mmax,
            channels=c.rot_channels,
            k=c.rot_k,
            r_max=c.rot_r_max,
            grid_level=c.rot_grid_level,
            ffn_activation=c.ffn_activation,
            **common,
        )
        # the training clouds' mean spread (m; NaN until fitted): the scene's scale is the
        # latest cloud's spread over it, so canonical lengths are metres at the training size
        self.register_buffer("ref_spread", torch.tensor(float("nan"), dtype=torch.float64))

    # ---------------------------------------------------------------- fitting and data
    def normalizer_layouts(self) -> dict[str, list[tuple[str, int]]]:
        return {}  # canonicalisation (centroid, spread) and classification need no statistics

    @property
    def fitted(self) -> bool:
        return bool(torch.isfinite(self.ref_spread)) and self.language_table.fitted

    @torch.no_grad()
    def fit_normalizer(self, data: Any) -> None:
        """The reference spread and the language table, from a dataset (``.store`` and
        ``.vocabulary``, e.g. :class:`~equimanip.data.KeyframeDataset`) or a store (its sorted
        distinct ``meta/instructions``). Fit before the optimizer is built: a learned language
        table's embedding is (re)initialised over the store's words."""
        from equimanip.data.dataset import instruction_vocabulary

        c = self.config
        store = fit_store(data, c.obs_keys, c.name)
        pc = store["point_cloud"]
        pc = as_float64(pc[fit_steps(len(pc))])
        check_fit_cloud(pc, c.name)
        if pc.shape[1] < c.n_points:
            raise ValueError(self._too_few(pc.shape[1], "the dataset's 'point_cloud'"))
        pc = self._subsample(pc[..., :3])
        _, spread = check_point_cloud(pc, 0, name="point_cloud")
        vocabulary = getattr(data, "vocabulary", None)
        if vocabulary is None:
            if not hasattr(store, "instructions"):
                raise ValueError(
                    f"policy {c.name!r} is language-conditioned: fit it on a dataset or store "
                    "with meta/instructions"
                )
            vocabulary = instruction_vocabulary(store)
        vocabulary = tuple(vocabulary)
        if vocabulary != tuple(sorted(set(vocabulary))):
            raise ValueError(
                f"policy {c.name!r}: the dataset's vocabulary {list(vocabulary)} is not sorted "
                "and distinct; its instruction ids would not index the language table (build "
                "the dataset with the default vocabulary)"
            )
        self.language_table.fit(vocabulary)  # checks every instruction before it changes
        self.ref_spread.fill_(float(spread.mean()))

    def make_dataset(self, store: Any, episodes: Any = None) -> Any:
        """A :class:`~equimanip.data.KeyframeDataset`; once fitted, its ids index this policy's
        vocabulary (an episode with an instruction the policy does not know is named)."""
        from equimanip.data import KeyframeDataset
        from equimanip.data.dataset import instruction_vocabulary

        vocab = self.language_table.vocabulary if self.language_table.fitted else None
        if vocab is None and self.colour_swaps is not None:  # ids for every swapped instruction
            vocab = closed_vocabulary(instruction_vocabulary(store), self.colour_swaps.words)
        return KeyframeDataset(
            store,
            obs_keys=self.config.obs_keys,
            episodes=episodes,
            vocabulary=vocab,
            needed_by=f"policy {self.config.name!r}",
        )

    # ---------------------------------------------------------------- input checks
    def _get(self, obs: Mapping[str, Any], key: str, b: int | None, width: int | None) -> Tensor:
        """The one observation step of ``key`` (b, 1, ...) checked (``inputs.observation``)
        -> (b, ...)."""
        hint = " (equimanip collect --point-rgb)" if key == "point_rgb" else ""
        x = observation(obs, key, self.config.name, n_steps=1, b=b, width=width, hint=hint)
        return x[:, -1]

    def _read_obs(self, obs: Mapping[str, Any]) -> dict[str, Tensor | None]:
        """Check every observation before any layer runs -> the latest step's cloud (b, n, 3),
        its centroid (b, 3) and spread (b,) (float64), agent_pos (b, 13), unit gravity (b, 3)
        float64 or None, colours (b, n, 3) or None."""
        c = self.config
        pc = self._get(obs, "point_cloud", None, None)
        b = pc.shape[0]
        if pc.ndim != 3 or pc.shape[-1] < 3:
            raise ValueError(
                f"observation 'point_cloud' must be (b, 1, n, 3[+k]); got {tuple(pc.shape)}"
            )
        if pc.shape[1] < c.n_points:
            raise ValueError(self._too_few(pc.shape[1], "observation 'point_cloud'"))
        idx = self._input_indices(b, pc.shape[1], pc.device)
        pc = gather_points(pc[..., :3], idx)
        agent = self._get(obs, "agent_pos", b, 13)
        centroid, spread = check_point_cloud(pc, 0, name="point_cloud")  # float64
        out: dict[str, Tensor | None] = {
            "points": pc,
            "centroid": centroid,
            "spread": spread,
            "agent": agent,
            "gravity": None,
            "rgb": None,
        }
        if self.observes_gravity:
            out["gravity"] = unit_gravity(self._get(obs, "gravity", b, 3).to(torch.float64))
        if self.observes_rgb:
            rgb = self._get(obs, "point_rgb", b, 3)
            n = obs.get("obs/point_cloud", obs.get("point_cloud")).shape[2]
            if rgb.shape[:2] != (b, n):
                raise ValueError(
                    f"observation 'point_rgb' must be (b, 1, n, 3) like point_cloud's "
                    f"{(b, 1, n)}; got {tuple(rgb.shape)}"
                )
            out["rgb"] = gather_points(rgb, idx)
        return out

    def _swap_colours(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The batch with each sample's colour words and colour points permuted together
        (EquActConfig.colour_swaps); needs ``obs/instruction_id`` and ``obs/point_rgb``."""
        for key in ("obs/instruction_id", "obs/point_rgb"):
            if key not in batch:
                raise ValueError(
                    f"colour_swaps: the training batch needs {key!r}; got {sorted(batch)}"
                )
        ids, rgb = self.colour_swaps(
            torch.as_tensor(batch["obs/instruction_id"]).reshape(-1),
            batch["obs/point_rgb"],
            self.language_table.vocabulary,
        )
        return {**batch, "obs/instruction_id": ids, "obs/point_rgb": rgb}

    def _too_few(self, n: int, what: str) -> str:
        c = self.config
        return (
            f"{what} has n={n} points, fewer than the n_points={c.n_points} that policy "
            f"{c.name!r} samples for its first level (collect with more points, or set "
            "n_points lower)"
        )

    def _check_fitted(self) -> None:
        if torch.compiler.is_compiling():
            return
        if not bool(torch.isfinite(self.ref_spread)):
            raise ValueError(
                "normalizer statistic for key 'point_cloud' (the reference spread ref_spread) "
                "is missing: call policy.fit_normalizer(dataset) first"
            )

    # ---------------------------------------------------------------- network
    def encode(self, obs: Mapping[str, Any]) -> tuple[Scene, Tensor, Tensor]:
        """Observations (world frame) -> the canonical scene, the language condition (b, d)
        and the EPTU features (b, S0, M, C0). Every input is checked first."""
        o = self._read_obs(obs)
        self._check_fitted()
        tokens, mask = self.language_table.lookup(obs)  # names an unknown instruction
        dtype = self.param_dtype
        if tokens.shape[0] != o["points"].shape[0]:
            raise ValueError(
                f"the batch has {tokens.shape[0]} instructions for {o['points'].shape[0]} "
                "observations"
            )
        scene = self.embedding(
            o["points"], o["agent"], o["gravity"], o["rgb"], o["centroid"], o["spread"],
            self.ref_spread, dtype,
        )  # fmt: skip
        cond = self.language(tokens.to(dtype), mask)
        feat = scene.feat if self.colour_query is None else self._colour_match(scene, cond)
        return scene, cond, self.eptu(scene.xyz, feat, cond, tie_rtol=scene.tie_rtol)

    def _colour_match(self, scene: Scene, cond: Tensor) -> Tensor:
        """The scene's inputs (b, S0, 4, c_in) with K more l = 0 channels: each cloud point's
        match exp(-|rgb - q_k|^2 / 2 w_k^2) to the instruction's colours q_k (b, K, 3) in
        [0, 1] and widths w_k (b, K) (zero on the virtual points) -> (b, S0, 4, c_in + K)."""
        b, s0, rows, _ = scene.feat.shape
        k = self.config.colour_queries
        out = self.colour_query(cond).unflatten(-1, (k, 4))  # (b, K, 4)
        query = torch.sigmoid(out[..., :3])
        width = F.softplus(out[..., 3] - 1.5) + 0.05  # ~0.25 at the start
        colour = scene.colour.to(query.dtype)  # (b, S0, 3)
        d2 = (colour[:, :, None] - query[:, None]).square().sum(-1)  # (b, S0, K)
        match = torch.exp(-d2 / (2 * width[:, None].square()))
        extra = match.new_zeros(b, s0, rows, k)
        v = self.config.virtual_points  # the virtual gripper points lead; they have no colour
        extra[:, v:, 0] = match[:, v:]
        return torch.cat([scene.feat, extra], dim=-1)

    def cloud_candidates(self, scene: Scene) -> Tensor:
        """Level-1 translation candidates (b, K1, 3) canonical: farthest-point samples of the
        first level (the TCP's virtual point first)."""
        idx = farthest_point_sampling(
            scene.xyz, self.config.trans_candidates[0], tie_rtol=scene.tie_rtol
        )
        return gather_points(scene.xyz, idx)

    def lattice_spacing(self, level: int) -> float:
        """Spacing (canonical m) of the level 2 or 3 lattice."""
        n, h = self.config.trans_candidates[level - 1], self.config.trans_half_widths[level - 2]
        return 2.0 * h / max(n - 1, 1)

    def lattice_candidates(self, scene: Scene, level: int, centre: Tensor) -> Tensor:
        """Candidates (b, n**3, 3) of level 2 or 3 around ``centre`` (b, 3), in the frame."""
        c = self.config
        u = lattice(c.trans_candidates[level - 1], c.trans_half_widths[level - 2],
                    device=centre.device)  # fmt: skip
        return centre[:, None] + torch.einsum("bij,qj->bqi", scene.frame, u)

    def _choose_position(
        self, scene: Scene, cond: Tensor, feat: Tensor
    ) -> tuple[list[Tensor], Tensor]:
        """Coarse to fine: each level's lattice centred on the previous level's winner ->
        the scores of the three levels and the position (b, 3) canonical."""
        ar = torch.arange(scene.xyz.shape[0], device=scene.xyz.device)
        scores, cand = [], self.cloud_candidates(scene)
        for level in range(1, 4):
            (s,), (off,) = self.translation([level - 1], scene.xyz, feat, [cand], cond)
            win = s.argmax(dim=1)  # (b,)
            best = cand[ar, win]  # (b, 3)
            scores.append(s)
            if level < 3:
                cand = self.lattice_candidates(scene, level + 1, best)
        if self.config.trans_offset:
            best = best + off[ar, win].to(best.dtype)
        return scores, best

    def _choose_rotation(self, coeffs: Tensor, frame: Tensor) -> tuple[Tensor, Tensor]:
        """Grid scores (b, r) and the rotation (b, 3, 3) world: the best cells, refined
        exactly (``rot_refine_steps``), or the grid's argmax."""
        c = self.config
        scores = self.rotation.grid_scores(coeffs, frame)
        if not c.rot_refine_steps:
            return scores, self.rotation.grid_rotations(frame, scores.argmax(dim=1))
        top = scores.topk(c.rot_refine_top, dim=1).indices  # (b, top)
        starts = self.rotation.grid_rotations(frame, top)  # (b, top, 3, 3)
        return scores, self.rotation.refine(coeffs.to(torch.float64), starts, c.rot_refine_steps)

    @torch.no_grad()
    def q_values(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The inference pass: ``trans_scores`` (3 tensors (b, q_l)), ``rot_scores`` (b, r)
        on ``rotation.grid_rotations(scene.frame)``, ``open_logit`` (b,), the chosen
        ``position`` (b, 3) and ``rotation`` (b, 3, 3) (world, float64) and the ``scene``.
        The scores are invariant under motions of the scene (tests/policies/test_equact.py)."""
        scene, cond, feat = self.encode(obs)
        trans_scores, position = self._choose_position(scene, cond, feat)
        coeffs, open_logit = self.rotation(scene.xyz, feat, position[:, None], cond)
        rot_scores, rotation = self._choose_rotation(coeffs, scene.frame)
        return {
            "trans_scores": trans_scores,
            "rot_scores": rot_scores,
            "open_logit": open_logit,
            "position": scene.to_world(position[:, None])[:, 0],
            "rotation": rotation,
            "scene": scene,
        }

    # ---------------------------------------------------------------- policy API
    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        a = check_keyframe_action(batch)  # (b, 10) world
        if self.colour_swaps is not None and self.training:
            batch = self._swap_colours(batch)
        c = self.config
        if self.training and (c.augment_tilt_deg or c.augment_yaw_deg):
            batch, a = augment_rotations(batch, a, c.augment_tilt_deg, c.augment_yaw_deg)
        scene, cond, feat = self.encode(batch)
        target = scene.to_canonical(a[:, None, :3])[:, 0]  # (b, 3) float64
        loss_t, metrics = self._translation_loss(scene, cond, feat, target)
        coeffs, open_logit = self.rotation(scene.xyz, feat, target[:, None], cond)
        loss_r, rot_err = self._rotation_loss(coeffs, scene.frame, _rotation(a[:, 3:9]))
        close = (a[:, 9] > 0).to(open_logit.dtype)
        loss_o = F.binary_cross_entropy_with_logits(open_logit, close)
        loss = loss_t + c.rot_loss_weight * loss_r + loss_o
        metrics.update(
            loss=loss,
            loss_trans=loss_t,
            loss_rot=loss_r,
            loss_open=loss_o,
            rot_err_deg=torch.rad2deg(rot_err),
            open_acc=((open_logit > 0).to(close.dtype) == close).to(close.dtype).mean(),
        )
        return loss, {k: v.detach() for k, v in metrics.items()}

    def _translation_loss(
        self, scene: Scene, cond: Tensor, feat: Tensor, target: Tensor
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Cross-entropy to the candidate nearest ``target`` (b, 3) canonical at every level
        (``trans_label="soft"``: to the Boltzmann label over the candidates' distances),
        levels 2 and 3 centred on the previous level's nearest candidate (teacher forcing:
        every candidate is known up front, so the three levels are scored in one call), and
        the offset's smooth L1 from the last level's nearest candidate."""
        ar = torch.arange(target.shape[0], device=target.device)
        cands, labels = [self.cloud_candidates(scene)], []
        for level in range(1, 4):
            if level > 1:
                cands.append(self.lattice_candidates(scene, level, cands[-1][ar, labels[-1]]))
            labels.append((cands[-1] - target[:, None]).norm(dim=-1).argmin(dim=1))  # (b,)
        scores, offsets = self.translation([0, 1, 2], scene.xyz, feat, cands, cond)
        if self.config.trans_label == "soft":
            temp = self.config.trans_label_temp
            soft = [torch.softmax(-(q - target[:, None]).norm(dim=-1) / temp, -1) for q in cands]
            loss = sum(F.cross_entropy(s, p.to(s.dtype)) for s, p in zip(scores, soft))
        else:
            loss = sum(F.cross_entropy(s, y) for s, y in zip(scores, labels))
        if self.config.trans_offset:  # in units of the finest spacing
            unit = self.lattice_spacing(3)
            rest = (target - cands[-1][ar, labels[-1]]) / unit
            pred = offsets[-1][ar, labels[-1]] / unit
            loss = loss + F.smooth_l1_loss(pred, rest.to(pred.dtype), beta=0.5)
        hits = [(s.argmax(dim=1) == y).to(s.dtype).mean() for s, y in zip(scores, labels)]
        return loss, {"trans_acc_l1": hits[0], "trans_acc_l3": hits[2]}

    def _rotation_loss(
        self, coeffs: Tensor, frame: Tensor, target: Tensor
    ) -> tuple[Tensor, Tensor]:
        """KL divergence from the soft label (a Gaussian of width ``rot_label_deg`` over the
        geodesic distance of every grid rotation to ``target`` (b, 3, 3)) to the grid's
        softmax (the soft-label cross-entropy less the label's entropy: 0 at the optimum),
        and the angle (b,) of the grid's argmax to the target (a metric)."""
        logq = torch.log_softmax(self.rotation.grid_scores(coeffs, frame), dim=-1)  # (b, r)
        angles = self.rotation.grid_angles(frame, target).to(logq.dtype)  # (b, r)
        sigma = float(np.deg2rad(self.config.rot_label_deg))
        p = torch.softmax(-0.5 * (angles / sigma) ** 2, dim=-1)
        loss = (p * (torch.log(p.clamp_min(1e-30)) - logq)).sum(-1).mean()
        return loss, angles.gather(1, logq.argmax(dim=1, keepdim=True)).mean()

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> Tensor:
        q = self.q_values(obs)
        rot = q["rotation"]
        finger = torch.where(q["open_logit"] > 0, 1.0, -1.0).to(torch.float64)
        action = torch.cat([q["position"], rot[..., 0], rot[..., 1], finger[:, None]], dim=-1)
        pc = obs.get("obs/point_cloud", obs.get("point_cloud"))  # checked by encode()
        return action[:, None].to(torch.promote_types(self.param_dtype, pc.dtype))

    def scene_scale(self, batch: Mapping[str, Any]) -> Tensor:
        """(b,) float64: the latest cloud's spread over the training clouds' (the controller's
        lengths scale with it, so ``sim3`` scenes are served)."""
        pc = batch.get("obs/point_cloud", batch.get("point_cloud"))
        if pc is None:
            raise ValueError(f"scene_scale needs 'point_cloud'; got {sorted(batch)}")
        pc = torch.as_tensor(pc)
        self._check_fitted()
        _, spread = check_point_cloud(self._subsample(pc.reshape(-1, *pc.shape[-2:])[..., :3]), 0)
        return spread.reshape(pc.shape[0], -1)[:, -1] / self.ref_spread.to(torch.float64)

    def make_controller(self, seed: int = 0) -> KeyframeController:
        """The rollout controller: the expert's motion between keyframes, scaled with the
        scene; ``max_keyframes`` predictions per episode."""
        return KeyframeController(
            self,
            generator=torch.Generator().manual_seed(seed),
            max_keyframes=self.config.max_keyframes,
        )


def _rotation(d6: Tensor) -> Tensor:
    """(b, 6) -> (b, 3, 3) float64 by Gram-Schmidt."""
    return rotation_6d_to_matrix(d6.to(torch.float64))


register_policy("equact")(EquActConfig, EquActPolicy)
