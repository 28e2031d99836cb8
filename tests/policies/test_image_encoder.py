"""ImageEncoder: ResNet-18 size, output shape, crops, gradients, named errors on bad frames."""

import pytest
import torch

from equimanip.policies.components import (
    ImageEncoder,
    ImageEncoderConfig,
    ResNet18Trunk,
    crop_images,
    rotate_images,
)


def _params(m):
    return sum(p.numel() for p in m.parameters())


def _resnet18_trunk_params(w):
    """Counted from ResNet-18's layer list: convs without bias, a norm (2 c) after each."""
    n, c = 3 * w * 49 + 2 * w, w  # stem
    for c_out in (w, 2 * w, 4 * w, 8 * w):
        for _ in range(2):
            n += c * c_out * 9 + c_out * c_out * 9 + 4 * c_out
            if c != c_out:
                n += c * c_out + 2 * c_out  # 1x1 shortcut + norm
            c = c_out
    return n


def test_parameter_counts():
    # torchvision's resnet18 has 11,689,512 parameters, of which its fc layer is 513,000
    assert _resnet18_trunk_params(64) == 11_689_512 - 513_000
    assert _params(ResNet18Trunk(64)) == 11_176_512
    cpu = ImageEncoder(ImageEncoderConfig.cpu())
    assert cpu.config.width == 16 and _params(cpu.trunk) == _resnet18_trunk_params(16)
    assert _params(cpu.trunk) < 0.07 * 11_176_512


def test_output_shape_and_gradient():
    torch.manual_seed(0)
    enc = ImageEncoder(ImageEncoderConfig.tiny())
    frames = torch.randint(0, 256, (2, 3, 84, 84, 3), dtype=torch.uint8)  # (b, t, H, W, 3)
    y = enc(frames)
    assert y.shape == (2, 3, 32)
    y.square().sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().max() > 0, name
    # uint8 and the same frames as float in [0, 1] give the same features
    enc.eval()
    torch.testing.assert_close(enc(frames), enc(frames.float() / 255.0))
    avg = ImageEncoder(ImageEncoderConfig.tiny(pooling="avg", crop_shape=None))
    assert avg(frames[:, 0]).shape == (2, 32)


def test_crops():
    img = torch.arange(2 * 10 * 12 * 3).reshape(2, 10, 12, 3)
    centre = crop_images(img, (6, 8), random=False)
    torch.testing.assert_close(centre, img[:, 2:8, 2:10])
    gen = torch.Generator().manual_seed(0)
    crops = crop_images(img.repeat(8, 1, 1, 1), (6, 8), random=True, generator=gen)
    offsets = set()
    for k, crop in enumerate(crops):
        top, left = divmod(int(crop[0, 0, 0] - img[k % 2, 0, 0, 0]) // 3, 12)
        torch.testing.assert_close(crop, img[k % 2, top : top + 6, left : left + 8])
        offsets.add((top, left))
    assert len(offsets) > 1  # a random crop per image


def test_train_random_crop_eval_centre_crop():
    torch.manual_seed(0)
    cfg = ImageEncoderConfig.tiny(image_shape=(80, 80), crop_shape=(72, 72))
    enc = ImageEncoder(cfg)
    frames = torch.randint(0, 256, (3, 80, 80, 3), dtype=torch.uint8)
    uncropped = ImageEncoder(ImageEncoderConfig.tiny(image_shape=(72, 72), crop_shape=None))
    uncropped.load_state_dict(enc.state_dict())
    enc.eval()
    torch.testing.assert_close(enc(frames), uncropped(frames[:, 4:76, 4:76]))
    enc.train()
    a = enc(frames, generator=torch.Generator().manual_seed(1))
    b = enc(frames, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, enc(frames, generator=torch.Generator().manual_seed(2)))


def test_rotate_images_turns_about_the_centre():
    torch.manual_seed(0)
    img = torch.rand(3, 6, 6, 3, dtype=torch.float64)
    deg = torch.tensor([0.0, 90.0, -90.0])
    out = rotate_images(img, deg)
    torch.testing.assert_close(out[0], img[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(out[1], torch.rot90(img[1], 1, dims=(0, 1)), rtol=0, atol=1e-12)
    torch.testing.assert_close(out[2], torch.rot90(img[2], -1, dims=(0, 1)), rtol=0, atol=1e-12)
    # a frame wider than tall: the central square turns as a square (the aspect ratio is kept)
    wide = torch.rand(1, 6, 10, 3, dtype=torch.float64)
    turned = rotate_images(wide, torch.tensor([90.0]))
    expected = torch.rot90(wide[0, :, 2:8], 1, dims=(0, 1))
    torch.testing.assert_close(turned[0, :, 2:8], expected, rtol=0, atol=1e-12)
    # 45 degrees is not a pixel permutation: the corners take the edges' values, nothing is 0
    ones = rotate_images(torch.ones(1, 8, 8, 3), torch.tensor([45.0]))
    torch.testing.assert_close(ones, torch.ones(1, 8, 8, 3))


def test_training_rotation_is_random_and_off_at_eval():
    torch.manual_seed(0)
    cfg = ImageEncoderConfig.tiny(rotation_deg=180.0)
    enc = ImageEncoder(cfg)
    plain = ImageEncoder(ImageEncoderConfig.tiny())
    plain.load_state_dict(enc.state_dict())
    frames = torch.randint(0, 256, (4, 84, 84, 3), dtype=torch.uint8)
    enc.eval(), plain.eval()
    torch.testing.assert_close(enc(frames), plain(frames), rtol=0, atol=0)
    enc.train(), plain.train()
    a = enc(frames, generator=torch.Generator().manual_seed(1))
    b = enc(frames, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, plain(frames, generator=torch.Generator().manual_seed(1)))
    # rotation_deg = 0 draws nothing more: the crops of a config without it are unchanged
    zero = ImageEncoder(ImageEncoderConfig.tiny(rotation_deg=0.0))
    zero.load_state_dict(enc.state_dict())
    zero.train()
    torch.testing.assert_close(
        zero(frames, generator=torch.Generator().manual_seed(3)),
        plain(frames, generator=torch.Generator().manual_seed(3)),
        rtol=0,
        atol=0,
    )


def test_bad_frames_raise_named_errors():
    enc = ImageEncoder(ImageEncoderConfig.tiny())
    ok = torch.zeros(2, 84, 84, 3, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"'wrist_rgb' must have shape .*channels-first"):
        enc(torch.zeros(2, 3, 84, 84))
    with pytest.raises(ValueError, match=r"'wrist_rgb' must have shape \(b, ..., 84, 84, 3\)"):
        enc(torch.zeros(2, 64, 64, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="'wrist_rgb' must have shape"):
        enc(ok[0])  # no batch dim
    with pytest.raises(ValueError, match="'wrist_rgb' must be uint8 .* got torch.int64"):
        enc(ok.long())
    with pytest.raises(ValueError, match=r"'wrist_rgb' as floating point must lie in \[0, 1\]"):
        enc(ok.float() + 255.0)
    nan = ok.float()
    nan[0, 3, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="'wrist_rgb' contains NaN"):
        enc(nan)
    with pytest.raises(ValueError, match="'other_cam' must be a torch.Tensor"):
        ImageEncoder(ImageEncoderConfig.tiny(), key="other_cam")(ok.numpy())
    with pytest.raises(ValueError, match="crop_shape"):
        ImageEncoderConfig(crop_shape=(90, 90))
    with pytest.raises(ValueError, match="pooling"):
        ImageEncoderConfig(pooling="max")
    for bad in (-1.0, 181.0, float("nan"), "90", True):
        with pytest.raises(ValueError, match=r"rotation_deg=.* must be a number in \[0, 180\]"):
            ImageEncoderConfig(rotation_deg=bad)
    with pytest.raises(ValueError, match=r"spatial_softmax pooling needs .* \(32, 32\)"):
        ImageEncoderConfig(image_shape=(40, 40), crop_shape=(32, 32))
    assert ImageEncoderConfig(image_shape=(32, 32), crop_shape=None, pooling="avg")
    with pytest.raises(ValueError, match="width=0"):
        ImageEncoderConfig(width=0)
