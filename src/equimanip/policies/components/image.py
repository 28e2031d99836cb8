"""Wrist-camera image encoder: a ResNet-18 with GroupNorm, trained from scratch (Diffusion Policy).

    wrist_rgb (..., H, W, 3) uint8 (or float in [0, 1])
      -> [training, rotation_deg > 0: each frame turned by a random angle about its centre]
      -> crop (random in training, centred at eval; 84 -> 76)
      -> [0, 1] -> per-channel (x - mean) / std
      -> ResNet-18 trunk (..., 8w, h', w')       w = 64 ("paper"), 16 ("cpu")
      -> spatial softmax: K keypoints' expected (x, y)  (..., 2K)   [or global average pool]
      -> Linear -> (..., out_dim = 128)

As Diffusion Policy uses it (its robomimic image encoder): every BatchNorm is a GroupNorm with
``channels // 16`` groups (BatchNorm's batch statistics interact badly with EMA weights, and
GroupNorm keeps samples independent), global average pooling is replaced by a spatial softmax
(keeps where things are in the image), and the weights start from scratch (nothing can be
downloaded here). torchvision does not import beside this torch, so the network is written here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["ImageEncoder", "ImageEncoderConfig", "ResNet18Trunk", "crop_images", "rotate_images"]

POOLINGS = ("spatial_softmax", "avg")


def _pair(name: str, v) -> tuple[int, int]:
    v = tuple(v) if isinstance(v, (tuple, list)) else v
    if not (isinstance(v, tuple) and len(v) == 2 and all(isinstance(i, int) and i > 0 for i in v)):
        raise ValueError(f"ImageEncoderConfig.{name}={v!r} must be (height, width), positive ints")
    return v


@dataclass(kw_only=True)
class ImageEncoderConfig:
    """ResNet-18 image encoder. The defaults are the "paper" sizes (E3Flow Table C.2 / C.3:
    84 px, ResNet-18, 128-d); ``.cpu()`` narrows the trunk, ``.tiny()`` is for tests.

    Attributes:
        image_shape: (H, W) of the observed frames (checked at every call).
        crop_shape: (h, w) crop, random per frame in training and centred at eval (Diffusion
            Policy: 84 -> 76); None: no crop.
        rotation_deg: a training augmentation (0: none): each frame turned about its centre by
            an angle drawn uniformly in ±rotation_deg before the crop (bilinear, edges
            extended). Not what a roll of the gripper does to the benchmark's wrist camera
            (off the approach axis, the fingers in view), but with E3Flow's
            ``gripper_axes="approach"`` it makes the image features insensitive to the scene
            turning around the gripper, as the rest of the input is (docs/e3flow.md).
        width: channels of the stem and first stage; the stages have w, 2w, 4w, 8w (ResNet-18:
            64).
        out_dim: feature size (E3Flow / Diffusion Policy: 128 / 64).
        pooling: "spatial_softmax" (Diffusion Policy's choice) or "avg" (ResNet's own).
        num_keypoints: spatial-softmax keypoints (robomimic: 32).
        group_channels: channels per GroupNorm group (Diffusion Policy: 16).
        mean, std: per-channel statistics on the [0, 1] scale; the defaults map [0, 1] to
            [-1, 1] (Diffusion Policy's image range normaliser).
    """

    image_shape: tuple[int, int] = (84, 84)
    crop_shape: tuple[int, int] | None = (76, 76)
    rotation_deg: float = 0.0
    width: int = 64
    out_dim: int = 128
    pooling: str = "spatial_softmax"
    num_keypoints: int = 32
    group_channels: int = 16
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def __post_init__(self) -> None:
        self.image_shape = _pair("image_shape", self.image_shape)
        if self.crop_shape is not None:
            self.crop_shape = _pair("crop_shape", self.crop_shape)
            if any(c > i for c, i in zip(self.crop_shape, self.image_shape)):
                raise ValueError(f"{self.crop_shape=} must fit inside {self.image_shape=}")
        r = self.rotation_deg
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r <= 180.0:
            raise ValueError(f"ImageEncoderConfig.rotation_deg={r!r} must be a number in [0, 180]")
        self.rotation_deg = float(r)
        for f in ("width", "out_dim", "num_keypoints", "group_channels"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ImageEncoderConfig.{f}={v!r} must be a positive int")
        if self.pooling not in POOLINGS:
            raise ValueError(f"{self.pooling=} must be one of {POOLINGS}")
        size = self.crop_shape or self.image_shape
        if self.pooling == "spatial_softmax" and min(size) <= 32:
            # the trunk down-samples by 32: a 1 x 1 map has one position, and a spatial softmax
            # over it returns the same coordinates for every image
            raise ValueError(
                f"spatial_softmax pooling needs the encoder's input (crop_shape or image_shape, "
                f"here {size}) larger than 32 x 32; use pooling='avg' for smaller images"
            )
        self.mean, self.std = tuple(self.mean), tuple(self.std)
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError(f"{self.mean=} and {self.std=} must be 3 values, std > 0")

    @classmethod
    def paper(cls, **kwargs) -> ImageEncoderConfig:
        """ResNet-18 (width 64, 11.2 M trunk parameters), 84 -> 76 crop, 128-d."""
        return cls(**kwargs)

    @classmethod
    def cpu(cls, **kwargs) -> ImageEncoderConfig:
        """Width 16 (1/16 of ResNet-18's multiply-adds, 0.7 M trunk parameters), 128-d."""
        return cls(**{"width": 16, **kwargs})

    @classmethod
    def tiny(cls, **kwargs) -> ImageEncoderConfig:
        """Test sizes: width 8, 8 keypoints, 32-d."""
        return cls(**{"width": 8, "num_keypoints": 8, "out_dim": 32, **kwargs})


def _group_norm(c: int, group_channels: int) -> nn.GroupNorm:
    g = max(1, c // group_channels)
    while c % g:  # the largest group count <= c // group_channels that divides c
        g -= 1
    return nn.GroupNorm(g, c)


class _BasicBlock(nn.Module):
    """ResNet's basic block: (3x3 conv, norm, ReLU, 3x3 conv, norm) + shortcut, ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int, group_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(c_out, group_channels)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(c_out, group_channels)
        self.shortcut = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), _group_norm(c_out, group_channels)
            )

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.norm1(self.conv1(x)))
        return torch.relu(self.norm2(self.conv2(y)) + self.shortcut(x))


class ResNet18Trunk(nn.Module):
    """ResNet-18 without its pooling and classifier, GroupNorm for BatchNorm:
    ``(n, 3, H, W) -> (n, 8 width, ceil(H / 32), ceil(W / 32))``."""

    def __init__(self, width: int = 64, group_channels: int = 16) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, 2, 3, bias=False),
            _group_norm(width, group_channels),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages, c = [], width
        for i, c_out in enumerate(width * 2**k for k in range(4)):
            stride = 1 if i == 0 else 2
            stages.append(
                nn.Sequential(
                    _BasicBlock(c, c_out, stride, group_channels),
                    _BasicBlock(c_out, c_out, 1, group_channels),
                )
            )
            c = c_out
        self.stages = nn.Sequential(*stages)
        self.out_channels = c
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        return self.stages(self.stem(x))


class SpatialSoftmax(nn.Module):
    """1x1 conv to K keypoint maps, softmax over positions, expected (x, y) in [-1, 1]:
    ``(n, c, h, w) -> (n, 2K)`` ordered ``[x_1, y_1, x_2, y_2, ...]``."""

    def __init__(self, c_in: int, num_keypoints: int) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(c_in, num_keypoints, 1)

    def forward(self, x: Tensor) -> Tensor:
        logits = self.keypoints(x)  # (n, K, h, w)
        n, k, h, w = logits.shape
        prob = torch.softmax(logits.reshape(n, k, h * w), dim=-1).reshape(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        ex = (prob.sum(-2) * xs).sum(-1)  # (n, K)
        ey = (prob.sum(-1) * ys).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(n, 2 * k)


def crop_images(
    images: Tensor,
    crop_shape: tuple[int, int],
    *,
    random: bool,
    generator: torch.Generator | None = None,
) -> Tensor:
    """``(n, H, W, C) -> (n, h, w, C)``: a random crop per image (offsets drawn with
    ``generator``) or the centred crop (offset ``(H - h) // 2``)."""
    n, big_h, big_w = images.shape[:3]
    h, w = crop_shape
    if not random:
        top, left = (big_h - h) // 2, (big_w - w) // 2
        return images[:, top : top + h, left : left + w]
    dev = images.device
    top = torch.randint(0, big_h - h + 1, (n,), generator=generator, device=dev)
    left = torch.randint(0, big_w - w + 1, (n,), generator=generator, device=dev)
    rows = (top[:, None] + torch.arange(h, device=dev))[:, :, None]  # (n, h, 1)
    cols = (left[:, None] + torch.arange(w, device=dev))[:, None, :]  # (n, 1, w)
    return images[torch.arange(n, device=dev)[:, None, None], rows, cols]  # (n, h, w, C)


def rotate_images(images: Tensor, degrees: Tensor) -> Tensor:
    """``(n, H, W, C)`` float, ``degrees (n,)`` -> ``(n, H, W, C)``: each image turned about its
    centre by its angle (bilinear; pixels from outside the frame take the nearest edge's value).
    Positive angles turn the content counter-clockwise as displayed (row 0 at the top): 90 is
    ``torch.rot90(images, 1, dims=(1, 2))``."""
    h, w = images.shape[1:3]
    angle = degrees.to(images.dtype) * (torch.pi / 180.0)
    c, s = torch.cos(angle), torch.sin(angle)
    # grid_sample's coordinates are normalised per axis (x by w / 2, y by h / 2); the rotation
    # is in pixels, so the off-diagonal terms carry the aspect ratio
    zero = torch.zeros_like(c)
    theta = torch.stack(
        [torch.stack([c, -s * h / w, zero], -1), torch.stack([s * w / h, c, zero], -1)], -2
    )  # (n, 2, 3): output pixel -> where it is read from in the input
    x = images.permute(0, 3, 1, 2)  # (n, C, H, W)
    grid = torch.nn.functional.affine_grid(theta, list(x.shape), align_corners=False)
    out = torch.nn.functional.grid_sample(
        x, grid, mode="bilinear", padding_mode="border", align_corners=False
    )
    return out.permute(0, 2, 3, 1)


class ImageEncoder(nn.Module):
    """``images (..., H, W, 3)`` channels-last, uint8 in 0..255 or float in [0, 1] (the store's
    ``wrist_rgb`` layout) -> ``(..., out_dim)``. Invalid input raises ValueError naming
    ``key`` before the network runs. See the module docstring for the pipeline.
    """

    def __init__(self, config: ImageEncoderConfig, key: str = "wrist_rgb") -> None:
        super().__init__()
        self.config, self.key = config, key
        self.trunk = ResNet18Trunk(config.width, config.group_channels)
        c = self.trunk.out_channels
        if config.pooling == "spatial_softmax":
            self.pool: nn.Module = SpatialSoftmax(c, config.num_keypoints)
            pooled = 2 * config.num_keypoints
        else:
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            pooled = c
        self.proj = nn.Linear(pooled, config.out_dim)
        self.out_dim = config.out_dim
        self.register_buffer("mean", torch.tensor(config.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(config.std).view(1, 3, 1, 1), persistent=False)

    def check(self, images: Tensor) -> None:
        """ValueError naming ``self.key`` unless ``images`` is a valid ``(..., H, W, 3)``."""
        key, (h, w) = self.key, self.config.image_shape
        if not isinstance(images, Tensor):
            raise ValueError(f"{key!r} must be a torch.Tensor, got {type(images).__name__}")
        shape = tuple(images.shape)
        if images.ndim < 4 or shape[-3:] != (h, w, 3):
            hint = ""
            if images.ndim >= 4 and shape[-3] == 3:
                hint = " (it looks channels-first: pass (..., H, W, 3), channels last)"
            raise ValueError(
                f"{key!r} must have shape (b, ..., {h}, {w}, 3) (channels last, "
                f"image_shape={self.config.image_shape}), got {shape}{hint}"
            )
        if images.dtype == torch.uint8:
            return
        if not images.is_floating_point():
            raise ValueError(
                f"{key!r} must be uint8 (0..255) or floating point in [0, 1], got {images.dtype}"
            )
        if torch.compiler.is_compiling():
            return
        if not bool(torch.isfinite(images).all()):
            raise ValueError(f"{key!r} contains NaN or inf values")
        lo, hi = float(images.min()), float(images.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"{key!r} as floating point must lie in [0, 1], got values in [{lo:.4g}, "
                f"{hi:.4g}] (pass uint8 frames as they are stored)"
            )

    def forward(self, images: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Random turns and crops (drawn with ``generator``, in that order) in training mode,
        centred crops in eval."""
        self.check(images)
        lead = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:])  # (n, H, W, 3)
        dtype = self.proj.weight.dtype
        x = x.to(dtype) / 255.0 if x.dtype == torch.uint8 else x.to(dtype)
        if self.training and self.config.rotation_deg > 0.0:
            u = torch.rand(x.shape[0], generator=generator, device=x.device, dtype=dtype)
            x = rotate_images(x, (2.0 * u - 1.0) * self.config.rotation_deg)
        if self.config.crop_shape is not None:
            x = crop_images(x, self.config.crop_shape, random=self.training, generator=generator)
        x = x.permute(0, 3, 1, 2)  # (n, 3, h, w), channels-last in memory
        x = (x - self.mean.to(dtype)) / self.std.to(dtype)
        return self.proj(self.pool(self.trunk(x))).reshape(*lead, self.out_dim)
