"""The same code on CUDA: a short run there tracks as the CPU run does (skipped without a GPU)."""

from __future__ import annotations

import numpy as np
import pytest
import slam_fixtures as sf
import torch

from neuv_slam.datasets import make_dataset
from neuv_slam.metrics.trajectory import ate
from neuv_slam.slam.system import SlamSystem

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def test_five_frames_on_cuda_track_as_on_cpu(tmp_path_factory):
    """Float rounding differs between the devices' kernels, so the trajectories are compared with a
    tolerance (1 mm, against GT within 1 cm), not bit for bit."""
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory), "data.max_frames=5")
    ds = make_dataset(cfg.data)
    poses = {}
    for device in ("cpu", "cuda"):
        system = SlamSystem(cfg, device)
        for i in range(len(ds)):
            system.process(ds[i])
        assert system.nmap.device.type == device
        poses[device], gt = system.traj.arrays()
    np.testing.assert_allclose(poses["cuda"][:, :3, 3], poses["cpu"][:, :3, 3], atol=1e-3)
    assert ate(poses["cuda"], gt, align="none")["rmse_cm"] < 1.0
