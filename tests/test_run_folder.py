"""Every file of the run-folder contract (issue 4, item 4) exists and parses, and they agree.

Judged on the command-line run of the shared 30-frame synthetic sequence (tests/slam_fixtures.py).
traj_est.tum is read back by evo, and evo's ATE on the two TUM files must reproduce metrics.json.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import slam_fixtures as sf
import trimesh
import yaml
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.tools import file_interface

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.metrics.trajectory import read_matrices
from neuv_slam.runs.folder import load_run

CONTRACT = [
    "config.yaml",
    "log.txt",
    "traj_est.tum",
    "traj_est.txt",
    "traj_gt.tum",
    "mesh.ply",
    "checkpoint.pt",
    "metrics.json",
    "plots/trajectory.png",
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return sf.cli_run(tmp_path_factory, sf.scene_cache(tmp_path_factory))


@pytest.fixture(scope="module")
def dataset(run_dir):
    return make_dataset(load_config(run_dir / "config.yaml").data)


pytestmark = pytest.mark.slow


def test_every_contract_file_exists(run_dir):
    for name in CONTRACT:
        assert (run_dir / name).is_file() and (run_dir / name).stat().st_size > 0, name
    assert list((run_dir / "plots").glob("render_*.png"))


def test_config_is_resolved_with_commit_and_loadable(run_dir):
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert len(saved["_run"]["git_commit"]) >= 7
    cfg = load_config(run_dir / "config.yaml")
    assert cfg.mapping.iters == 8 and cfg.data.synthetic.width == 80
    assert cfg.output.dir == str(run_dir)


def test_log_has_every_frame(run_dir):
    text = (run_dir / "log.txt").read_text()
    for i in range(sf.N_FRAMES):
        assert f" frame {i}: " in text, i


def test_trajectories_read_back_by_evo(run_dir, dataset):
    est = file_interface.read_tum_trajectory_file(str(run_dir / "traj_est.tum"))
    gt = file_interface.read_tum_trajectory_file(str(run_dir / "traj_gt.tum"))
    assert est.num_poses == gt.num_poses == sf.N_FRAMES
    # The synthetic scene has no timestamps: the frame index stands in.
    np.testing.assert_array_equal(est.timestamps, np.arange(sf.N_FRAMES, dtype=float))
    exact = sf.estimate(run_dir)
    online = file_interface.read_tum_trajectory_file(str(run_dir / "traj_online.tum"))
    np.testing.assert_allclose(online.positions_xyz, sf.poses(run_dir)[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(est.positions_xyz, exact[:, :3, 3], atol=1e-9)
    # Quaternions re-orthonormalise rotations computed in float32 and composed with the refined
    # keyframe's (off by up to ~1e-6).
    np.testing.assert_allclose(np.stack(est.poses_se3), exact, atol=5e-6)
    np.testing.assert_allclose(read_matrices(run_dir / "traj_est.txt"), exact, atol=1e-9)
    gt_exact = np.stack([dataset[i].c2w_gt for i in range(sf.N_FRAMES)])
    np.testing.assert_allclose(np.stack(gt.poses_se3), gt_exact, atol=1e-9)

    # evo's ATE (rigid alignment, no scale) must reproduce metrics.json's.
    gt, est = sync.associate_trajectories(gt, est)
    est.align(gt, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    ate = json.loads((run_dir / "metrics.json").read_text())["ate"]
    assert ate["rmse_cm"] == pytest.approx(100 * ape.get_statistic(evo_metrics.StatisticsType.rmse))
    assert ate["median_cm"] == pytest.approx(
        100 * ape.get_statistic(evo_metrics.StatisticsType.median)
    )


def test_metrics_keys(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["frames"] == sf.N_FRAMES and m["complete"] is True
    assert {"rmse_cm", "mean_cm", "median_cm", "protocol"} <= set(m["ate"])
    timing = m["timing"]
    for key in ("tracking_ms_per_iter", "mapping_ms_per_iter", "wall_s", "fps"):
        assert timing[key] > 0, key
    assert timing["fps"] == pytest.approx(sf.N_FRAMES / timing["wall_s"])
    # The fixture's run ends with a refinement (mapping.final_iters=20): online_fps leaves it out.
    assert 0 < timing["refinement_s"] < timing["wall_s"]
    online = sf.N_FRAMES / (timing["wall_s"] - timing["refinement_s"])
    assert timing["online_fps"] == pytest.approx(online) and timing["online_fps"] > timing["fps"]
    memory = m["memory"]
    for key in ("embedding_mb", "decoder_mb", "sparse_voxels", "dense_voxels", "vertices"):
        assert memory[key] > 0, key
    assert memory["peak_rss_mb"] > 50


def test_mesh_is_coloured(run_dir):
    mesh = trimesh.load(run_dir / "mesh.ply", force="mesh")
    assert len(mesh.vertices) > 1000 and len(mesh.faces) > 1000
    colours = np.asarray(mesh.visual.vertex_colors)
    assert colours.shape == (len(mesh.vertices), 4)
    assert colours[:, :3].std(axis=0).min() > 5  # textured, not one flat colour


def test_checkpoint_reloads_the_run(run_dir):
    state = sf.final_state(run_dir)
    assert {"nmap", "mapper", "traj", "frames_done", "tracking_ms"} <= set(state)
    assert {"keyframes", "optimizers"} <= set(state["mapper"])
    run = load_run(run_dir)
    np.testing.assert_array_equal(run.poses, sf.poses(run_dir))
    assert run.indices == list(range(sf.N_FRAMES)) and run.keyframe_indices[0] == 0


def test_plots_are_images(run_dir):
    img = cv2.imread(str(run_dir / "plots" / "trajectory.png"))
    # the x-y path beside the position error over time (runs/plots.py; their data: test_plots.py)
    assert img is not None and img.shape == (640, 1280, 3)
    renders = sorted((run_dir / "plots").glob("render_*.png"))
    assert len(renders) == 2
    for path in renders:
        img = cv2.imread(str(path))
        # input | rendered | error, colour above depth, with colour bars
        assert img is not None and img.shape[1] >= 900 and 300 <= img.shape[0] < img.shape[1], path
