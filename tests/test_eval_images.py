"""PSNR / SSIM / MS-SSIM against closed forms, scikit-image and a scipy reference, on real frames."""

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter
from skimage.metrics import structural_similarity

from neuv_slam.metrics.image import MS_SSIM_WEIGHTS, ms_ssim, psnr, ssim

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
TUM_RGB = DATA / "tum_fr1_xyz_first150" / "rgb"
REPLICA = DATA / "replica_room0_first20" / "results"


def _frames(which: str, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Two consecutive real frames, (H, W, 3) float64 in [0, 1], resized to size = (W, H)."""
    files = (
        sorted(TUM_RGB.glob("*.png"))[:2]
        if which == "tum"
        else [REPLICA / "frame000000.jpg", REPLICA / "frame000005.jpg"]
    )
    if len(files) < 2 or not all(f.exists() for f in files):
        pytest.skip(f"real frames not found under {DATA}")
    out = []
    for f in files:
        bgr = cv2.imread(str(f), cv2.IMREAD_COLOR)
        out.append(cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)[..., ::-1] / 255.0)
    return out[0], out[1]


def _noisy(img: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(img + rng.normal(scale=sigma, size=img.shape), 0.0, 1.0)


def _t(a: np.ndarray, dtype=torch.float64) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)


def _skimage_ssim(a: np.ndarray, b: np.ndarray, full: bool = False):
    return structural_similarity(
        a,
        b,
        data_range=1.0,
        channel_axis=-1,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        full=full,
    )


def test_psnr_closed_form_and_mask():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.2, 0.8, size=(20, 30, 3))
    pred = gt + 0.1  # MSE = 0.01 exactly -> 20 dB
    assert psnr(_t(pred), _t(gt)).item() == pytest.approx(20.0, abs=1e-10)
    assert psnr(_t(pred), _t(gt), data_range=2.0).item() == pytest.approx(20 + 20 * np.log10(2))
    mask = np.zeros((20, 30), dtype=bool)
    mask[5:12, 3:20] = True
    pred[~mask] += 0.4  # outside the mask the error is 0.5; only the inside may count
    assert psnr(_t(pred), _t(gt), mask=torch.from_numpy(mask)).item() == pytest.approx(20.0)
    assert psnr(_t(pred), _t(gt)).item() < 15.0
    assert psnr(_t(gt), _t(gt)).item() == float("inf")


def test_psnr_batched_against_numpy():
    a, b = _frames("tum", (64, 48))
    c = _noisy(a, 0.05)
    batch = psnr(_t(np.stack([a, c])), _t(np.stack([b, a])))
    for got, (x, y) in zip(batch, [(a, b), (c, a)], strict=True):
        assert got.item() == pytest.approx(10 * np.log10(1.0 / np.mean((x - y) ** 2)), rel=1e-12)


@pytest.mark.parametrize("which", ["tum", "replica"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ssim_matches_skimage_on_real_frames(which, dtype):
    a, b = _frames(which, (80, 60) if which == "tum" else (120, 68))
    for x, y in [(a, b), (a, _noisy(a, 0.1)), (_noisy(b, 0.3, seed=1), b)]:
        ref = _skimage_ssim(x, y)
        got = ssim(_t(x, dtype), _t(y, dtype)).item()
        assert got == pytest.approx(ref, abs=1e-4 if dtype == torch.float32 else 1e-10)


def test_ssim_matches_skimage_on_random_images():
    rng = np.random.default_rng(1)
    x = rng.uniform(size=(23, 31, 3))
    y = np.clip(x + rng.normal(scale=0.2, size=x.shape), 0, 1)
    assert ssim(_t(x), _t(y)).item() == pytest.approx(_skimage_ssim(x, y), abs=1e-10)
    assert ssim(_t(x), _t(x)).item() == pytest.approx(1.0, abs=1e-12)


def test_masked_ssim_averages_the_map_over_window_centres():
    a, b = _frames("tum", (80, 60))
    rng = np.random.default_rng(2)
    mask = rng.uniform(size=(60, 80)) > 0.4
    _, S = _skimage_ssim(a, b, full=True)
    S = S[5:-5, 5:-5].mean(-1)  # skimage's full map, valid region, channel mean
    expected = S[mask[5:-5, 5:-5]].mean()
    got = ssim(_t(a), _t(b), mask=torch.from_numpy(mask)).item()
    assert got == pytest.approx(expected, abs=1e-10)


def test_ssim_batched_equals_per_image():
    a, b = _frames("replica", (60, 34))
    c = _noisy(b, 0.1)
    batch = ssim(_t(np.stack([a, c])), _t(np.stack([b, b])))
    assert batch.shape == (2,)
    assert batch[0].item() == pytest.approx(ssim(_t(a), _t(b)).item(), abs=1e-12)
    assert batch[1].item() == pytest.approx(ssim(_t(c), _t(b)).item(), abs=1e-12)


def _ms_ssim_reference(x: np.ndarray, y: np.ndarray) -> float:
    """From the definition with scipy: Gaussian moments, valid crop, 2x2 mean pooling."""
    c1, c2 = 0.01**2, 0.03**2
    per_channel = []
    for ch in range(x.shape[-1]):
        a, b = x[..., ch], y[..., ch]
        value = 1.0
        for j, w in enumerate(MS_SSIM_WEIGHTS):
            f = lambda im: gaussian_filter(im, 1.5, truncate=3.5)[5:-5, 5:-5]  # noqa: E731
            ma, mb = f(a), f(b)
            va, vb, vab = f(a * a) - ma**2, f(b * b) - mb**2, f(a * b) - ma * mb
            cs = (2 * vab + c2) / (va + vb + c2)
            lum = (2 * ma * mb + c1) / (ma**2 + mb**2 + c1)
            last = j == len(MS_SSIM_WEIGHTS) - 1
            value *= max((lum * cs if last else cs).mean(), 0.0) ** w
            h, wd = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
            a = a[:h, :wd].reshape(h // 2, 2, wd // 2, 2).mean((1, 3))
            b = b[:h, :wd].reshape(h // 2, 2, wd // 2, 2).mean((1, 3))
        per_channel.append(value)
    return float(np.mean(per_channel))


def test_ms_ssim_sanity_and_reference():
    a, b = _frames("tum", (241, 181))  # odd sizes exercise the pooling's dropped row/column
    f32 = torch.float32  # float64 depthwise convolutions are slow on CPU; float32 suffices here
    assert ms_ssim(_t(a, f32), _t(a, f32)).item() == pytest.approx(1.0, abs=1e-6)
    values = [ms_ssim(_t(_noisy(a, s), f32), _t(a, f32)).item() for s in (0.02, 0.05, 0.1, 0.2)]
    assert all(v1 > v2 for v1, v2 in itertools.pairwise(values)), values
    for x, y in [(a, b), (_noisy(a, 0.1), a)]:
        got = ms_ssim(_t(x, f32), _t(y, f32)).item()
        assert got == pytest.approx(_ms_ssim_reference(x, y), abs=1e-5)
    single = ms_ssim(_t(a), _t(b), weights=(1.0,)).item()  # one scale is plain SSIM
    assert single == pytest.approx(_skimage_ssim(a, b), abs=1e-10)


def test_ms_ssim_full_mask_equals_no_mask():
    x, y = (_t(im, torch.float32) for im in _frames("tum", (180, 180)))
    plain = ms_ssim(x, y).item()
    full = torch.ones(180, 180, dtype=torch.bool)
    assert ms_ssim(x, y, mask=full).item() == pytest.approx(plain, abs=1e-6)
    part = full.clone()
    part[:, :40] = False  # the coarsest scale keeps one window, centred on columns 80-95
    assert abs(ms_ssim(x, y, mask=part).item() - plain) > 1e-3


def test_bad_inputs_raise():
    x = torch.rand(20, 20, 3)
    with pytest.raises(ValueError, match="same shape"):
        psnr(x, torch.rand(20, 21, 3))
    with pytest.raises(ValueError, match="bool"):
        ssim(x, x, mask=torch.ones(20, 20))
    with pytest.raises(ValueError, match="selects no pixel"):
        psnr(x, x, mask=torch.zeros(20, 20, dtype=torch.bool))
    with pytest.raises(ValueError, match="non-finite"):
        ssim(x, x * float("nan"))
    with pytest.raises(ValueError, match="smaller than the 11x11"):
        ssim(torch.rand(8, 30, 3), torch.rand(8, 30, 3))
    with pytest.raises(ValueError, match="positive odd"):
        ssim(x, x, window=4)
    with pytest.raises(ValueError, match="at least 176x176"):
        ms_ssim(x, x)
    corner = torch.zeros(176, 176, dtype=torch.bool)
    corner[:60, :60] = True  # window centres survive down to scale 4, none at scale 5
    big = torch.rand(176, 176, 3)
    with pytest.raises(ValueError, match="at MS-SSIM scale 5 of 5 \\(11x11 pixels\\)"):
        ms_ssim(big, big, mask=corner)
    with pytest.raises(ValueError, match="float images"):
        psnr(torch.zeros(4, 4, 3, dtype=torch.uint8), torch.zeros(4, 4, 3, dtype=torch.uint8))
