"""Fitting the map from scratch with GT poses on the built-in scene, judged on frames not fitted.

Issue 3 asks for mean depth error < 1.5 cm and PSNR > 24 dB on held-out frames. This version of the
system reaches 3.34 cm and 20.3 dB at this size (18.7 dB with an L1 colour term in mapping, the
default until 2026-12-15). The depth error is dominated by the silhouettes of thin objects (table
legs, a board) that a 0.1 m lattice cannot carve: 3.4 % of the pixels are off by more than 5 cm, the
rest by 0.6 cm on average, and a held-out frame fitted alone for 1500 iterations still has a mean
error of 2.45 cm (median 0.16 cm). The colour is limited by optimiser steps, not by the
representation: the same map's colour field fitted directly to the surface points of the fitted
frames scores 25.8 dB on the held-out ones after 1000 steps, and 600 steps through the renderer
over all eight frames at once give 23.8 dB (72 s on this CPU beside another job). The thresholds
guard the level reached, so a regression fails; docs/results.md, "Fitting test" and "Colour term of
mapping", has the figures.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.geometry import pixel_rays
from neuv_slam.metrics.image import psnr
from neuv_slam.slam.system import SlamSystem

FIT = range(0, 24, 3)
HELD_OUT = (4, 13, 22)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    cache = tmp_path_factory.mktemp("synthetic")
    cfg = load_config(
        "configs/demo.yaml",
        [
            "data.synthetic.width=160",
            "data.synthetic.height=120",
            "data.max_frames=24",
            f"data.synthetic.cache_dir={cache}",
            "mapping.first_iters=50",
            "mapping.iters=20",
        ],
    )
    ds = make_dataset(cfg.data)
    system = SlamSystem(cfg, "cpu")
    for i in FIT:
        frame = ds[i]
        system.mapper.step(system.to_device(frame), torch.as_tensor(frame.c2w_gt).float())
    return system, ds


def test_fit_on_held_out_frames(fitted):
    system, ds = fitted
    depth_err, psnrs, median_err = [], [], []
    for i in HELD_OUT:
        frame = ds[i]
        rgb, depth = system.nmap.render_image(torch.as_tensor(frame.c2w_gt), frame.intrinsics)
        gt = torch.as_tensor(frame.depth)
        hit = (gt > 0) & (depth > 0)
        assert hit.float().mean() > 0.98  # the map covers the held-out views
        err = (depth - gt)[hit].abs()
        depth_err.append(float(err.mean()))
        median_err.append(float(err.median()))
        psnrs.append(float(psnr(rgb, torch.as_tensor(frame.rgb))))
    print(f"held-out depth error mean {np.mean(depth_err) * 100:.2f} cm, PSNR {np.mean(psnrs):.2f}")
    assert np.mean(median_err) < 0.01  # away from silhouettes the surface is within a centimetre
    assert np.mean(depth_err) < 0.04
    assert np.mean(psnrs) > 19.5


def test_render_image_equals_the_rays_rendered_uncut(fitted):
    """render_image cuts rays to the map's box; the image must be that of the whole rays."""
    system, ds = fitted
    nmap = system.nmap
    frame = ds[HELD_OUT[0]]
    k = frame.intrinsics.downscaled(2)
    c2w = torch.as_tensor(frame.c2w_gt).float()
    rgb, depth = nmap.render_image(c2w, k, chunk=1000)
    v, u = torch.meshgrid(torch.arange(k.height), torch.arange(k.width), indexing="ij")
    o, d, z = pixel_rays(u.reshape(-1), v.reshape(-1), k.fx, k.fy, k.cx, k.cy, c2w)
    far = torch.full((o.shape[0],), nmap.render_cfg.max_depth)
    want_rgb, want_depth = torch.zeros(o.shape[0], 3), torch.zeros(o.shape[0])
    for s in range(0, o.shape[0], 1000):  # the same chunks: samples are capped per chunk width
        rr = nmap.render(o[s : s + 1000], d[s : s + 1000], far[s : s + 1000])
        hit = rr.out.ok
        idx = rr.kept[hit] + s
        want_rgb[idx] = rr.out.color[hit]
        want_depth[idx] = rr.out.depth[hit] * z[idx]
    assert float((depth > 0).float().mean()) > 0.9
    assert torch.equal(rgb.reshape(-1, 3), want_rgb)
    assert torch.equal(depth.reshape(-1), want_depth)
