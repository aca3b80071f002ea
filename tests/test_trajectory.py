"""The trajectory re-expressed on the refined keyframes (slam.trajectory.on_keyframes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from neuv_slam.metrics.trajectory import read_tum
from neuv_slam.run import main
from neuv_slam.runs.folder import load_checkpoint
from neuv_slam.slam.trajectory import on_keyframes

REPO = Path(__file__).resolve().parent.parent


def _pose(rng: np.random.Generator) -> np.ndarray:
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    c2w[:3, 3] = rng.normal(0, 1, 3)
    return c2w


def test_keyframes_take_their_refined_poses_and_others_keep_their_relative_pose():
    rng = np.random.default_rng(0)
    indices = [0, 2, 3, 5, 7, 8, 11]
    online = np.stack([_pose(rng) for _ in indices])
    refined = {0: online[0], 5: _pose(rng), 11: _pose(rng), 40: _pose(rng)}  # 40 not in the run
    out = on_keyframes(online, indices, refined)
    pos = {index: n for n, index in enumerate(indices)}
    for k in (0, 5, 11):
        np.testing.assert_array_equal(out[pos[k]], refined[k])
    # The nearest keyframe by frame index (3 is 3 from 0 and 2 from 5).
    nearest = {0: 0, 2: 0, 3: 5, 5: 5, 7: 5, 8: 5, 11: 11}
    for index, k in nearest.items():
        n, m = pos[index], pos[k]
        before = np.linalg.inv(online[m]) @ online[n]  # pose relative to its keyframe, online
        after = np.linalg.inv(out[m]) @ out[n]
        np.testing.assert_allclose(after, before, atol=1e-12)
    # Frame 4 is 2 from keyframe 2 and 2 from keyframe 6: the tie goes to the earlier one.
    tie = on_keyframes(online[:5], [0, 2, 4, 6, 8], {2: refined[5], 6: refined[11]})
    np.testing.assert_allclose(
        np.linalg.inv(tie[1]) @ tie[2], np.linalg.inv(online[1]) @ online[2], atol=1e-12
    )
    np.testing.assert_array_equal(on_keyframes(online, indices, {}), online)


def test_a_run_writes_both_trajectories(tmp_path, make_folder):
    root = make_folder(n=5)
    cfg = tmp_path / "mine.yaml"
    cfg.write_text(
        f"inherit_from: {REPO / 'configs' / 'base.yaml'}\ndata:\n  dataset: folder\n  root: {root}\n"
        "tracking:\n  iters: 2\n  rays: 64\n  border: 2\nmapping:\n  iters: 2\n  first_iters: 3\n"
        "  rays: 128\n  final_iters: 5\n  keyframe_interval: 2\noutput:\n  render_frames: 1\n"
    )
    out = tmp_path / "run"
    assert main([str(cfg), "--output", str(out)]) == 0
    state = load_checkpoint(out / "checkpoint.pt")
    online = np.stack([p.numpy() for p in state["traj"]["c2w"]])
    keyframes = {kf["index"]: kf["c2w"].double().numpy() for kf in state["mapper"]["keyframes"]}
    assert len(keyframes) >= 2
    want = on_keyframes(online, state["traj"]["indices"], keyframes)
    np.testing.assert_allclose(np.loadtxt(out / "traj_est.txt").reshape(-1, 4, 4), want, atol=1e-6)
    _, online_tum = read_tum(out / "traj_online.tum")
    np.testing.assert_allclose(online_tum[:, :3, 3], online[:, :3, 3], atol=1e-6)
    metrics = json.loads((out / "metrics.json").read_text())
    assert "nearest keyframe" in metrics["ate"]["protocol"]
    assert "as tracked online" in metrics["ate_online"]["protocol"]
