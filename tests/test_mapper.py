"""Mapper: the sparse vertex optimiser against dense Adam, and checkpoints naming the optimiser."""

from __future__ import annotations

import re

import pytest
import slam_fixtures as sf
import torch

from neuv_slam.datasets import make_dataset
from neuv_slam.slam.mapper import refinement_lr_scale
from neuv_slam.slam.rays import draw_pixels, pixel_pool, sample_pixels
from neuv_slam.slam.system import SlamSystem


def _mapped(cache, optimizer: str, iters: int) -> SlamSystem:
    cfg = sf.slam_config(
        cache, f"mapping.vertex_optimizer={optimizer}", f"mapping.first_iters={iters}"
    )
    torch.manual_seed(0)  # the feature initialisation draws from the global generator
    system = SlamSystem(cfg, "cpu")
    if optimizer == "sparse_adam":
        # SparseAdam adds eps before its bias correction, Adam after: at step 1 Adam's eps equals
        # SparseAdam's eps / sqrt(1 - beta2). Matching them makes the first steps comparable also on
        # rows whose gradient is as small as eps.
        for group in system.mapper.optimizers[0].param_groups:
            group["eps"] *= (1.0 - group["betas"][1]) ** 0.5
    frame = make_dataset(cfg.data)[0]
    system.mapper.step(system.to_device(frame), torch.as_tensor(frame.c2w_gt).float())
    return system


def test_first_sparse_adam_step_equals_dense_adam(tmp_path_factory):
    # Adam's first step moves a row by -lr * g / (|g| + eps): a row without gradient stays put, so the
    # lazy (sparse) and the dense optimiser must agree after one iteration, through the compact gather,
    # the sparse gradient and SparseAdam. Later steps differ in the momentum of rows outside a batch.
    cache = sf.scene_cache(tmp_path_factory)
    sparse, dense = (_mapped(cache, opt, 1).nmap.field for opt in ("sparse_adam", "adam"))
    assert sparse.sparse_grad and not dense.sparse_grad
    for name in ("sdf_raw", "feat"):
        moved = getattr(dense, name) != getattr(_mapped(cache, "adam", 0).nmap.field, name)
        assert int(moved.any(dim=1).sum()) > 100  # the step touched many rows
        torch.testing.assert_close(getattr(sparse, name), getattr(dense, name), atol=1e-6, rtol=0)
    for ps, pd in zip(sparse.decoder.parameters(), dense.decoder.parameters(), strict=True):
        torch.testing.assert_close(ps, pd, atol=1e-6, rtol=0)


def test_checkpoint_of_another_vertex_optimizer_is_refused(tmp_path_factory):
    cache = sf.scene_cache(tmp_path_factory)
    state = _mapped(cache, "sparse_adam", 1).mapper.state_dict()
    dense = SlamSystem(sf.slam_config(cache, "mapping.vertex_optimizer=adam"), "cpu")
    with pytest.raises(ValueError, match=re.escape("--set mapping.vertex_optimizer=sparse_adam")):
        dense.mapper.load_state_dict(state)


def test_checkpoint_from_before_the_vertex_optimizer_key_loads(tmp_path_factory):
    # Run folders written before mapping.vertex_optimizer stored the one dense Adam as "optimizer".
    cache = sf.scene_cache(tmp_path_factory)
    state = _mapped(cache, "adam", 2).mapper.state_dict()
    state["optimizer"] = state.pop("optimizers")[0]
    system = SlamSystem(sf.slam_config(cache, "mapping.vertex_optimizer=adam"), "cpu")
    system.mapper.load_state_dict(state)
    want = state["optimizer"]["state"]
    got = system.mapper.optimizers[0].state_dict()["state"]
    assert got.keys() == want.keys()
    torch.testing.assert_close(got[0]["exp_avg"], want[0]["exp_avg"])


def _keyframe_errors(system: SlamSystem, dataset) -> list[float]:
    """Position error (metres) of every keyframe pose against GT."""
    return [
        float((kf.c2w[:3, 3].double() - torch.as_tensor(dataset.gt_pose(kf.index))[:3, 3]).norm())
        for kf in system.mapper.keyframes
    ]


def _mapped_at_gt(cache, *extra: str) -> tuple[SlamSystem, object]:
    cfg = sf.slam_config(cache, "mapping.keyframe_interval=3", *extra)
    dataset = make_dataset(cfg.data)
    system = SlamSystem(cfg, "cpu")
    for i in range(10):
        frame = dataset[i]
        system.mapper.step(system.to_device(frame), torch.as_tensor(frame.c2w_gt).float())
    return system, dataset


def test_global_refinement_pulls_a_displaced_keyframe_back(tmp_path_factory):
    # Map 10 frames at GT, then move one keyframe's pose 3 cm off: the refinement over all keyframes
    # fits the map to the others and the displaced pose to the map, and leaves the first one alone.
    system, dataset = _mapped_at_gt(sf.scene_cache(tmp_path_factory))
    kfs = system.mapper.keyframes
    assert len(kfs) >= 3
    first = kfs[0].c2w.clone()
    kfs[2].c2w = kfs[2].c2w.clone()
    kfs[2].c2w[:3, 3] += torch.tensor([0.03, 0.0, 0.0])
    before = _keyframe_errors(system, dataset)
    system.mapper.refine_keyframes(150)
    after = _keyframe_errors(system, dataset)
    assert torch.equal(kfs[0].c2w, first)
    assert before[2] > 0.029 and after[2] < 0.5 * before[2]
    assert max(after[1:]) < 0.02  # the others stay near GT


def test_global_refinement_off_or_without_pose_refinement_keeps_poses(tmp_path_factory):
    cache = sf.scene_cache(tmp_path_factory)
    system, _ = _mapped_at_gt(cache, "mapping.refine_poses=false")
    poses = [kf.c2w.clone() for kf in system.mapper.keyframes]
    sdf = system.nmap.field.sdf_raw.detach().clone()
    system.mapper.refine_keyframes(0)
    assert torch.equal(system.nmap.field.sdf_raw, sdf)
    system.mapper.refine_keyframes(5)
    assert not torch.equal(system.nmap.field.sdf_raw, sdf)  # the map was optimised
    for kf, pose in zip(system.mapper.keyframes, poses, strict=True):
        assert torch.equal(kf.c2w, pose)


def test_refinement_rates_decay_and_are_restored(tmp_path_factory, monkeypatch):
    assert refinement_lr_scale(0, 100) == 1.0
    assert refinement_lr_scale(50, 100) == pytest.approx(0.5)
    assert refinement_lr_scale(25, 100) == pytest.approx(0.5 + 0.5 * 2**-0.5)
    assert refinement_lr_scale(99, 100) == 0.01  # the floor
    system, _ = _mapped_at_gt(sf.scene_cache(tmp_path_factory))
    mapper = system.mapper
    base = [[g["lr"] for g in opt.param_groups] for opt in mapper.optimizers]
    seen = []
    iterate = mapper._iterate

    def spy(batches, pose_opt, t0):
        seen.append(
            ([g["lr"] for g in mapper.optimizers[1].param_groups], pose_opt.param_groups[0]["lr"])
        )
        return iterate(batches, pose_opt, t0)

    monkeypatch.setattr(mapper, "_iterate", spy)
    mapper.refine_keyframes(4)
    scales = [refinement_lr_scale(i, 4) for i in range(4)]
    assert [lrs for lrs, _ in seen] == [[base[1][0] * k] for k in scales]  # the decoder's rate
    assert [lr for _, lr in seen] == pytest.approx([mapper.cfg.lr_pose * k for k in scales])
    assert [[g["lr"] for g in opt.param_groups] for opt in mapper.optimizers] == base


@pytest.mark.parametrize("norm", ["mse", "l1"])
def test_mapping_uses_its_colour_loss_and_tracking_l1(tmp_path_factory, monkeypatch, norm):
    cache = sf.scene_cache(tmp_path_factory)
    cfg = sf.slam_config(cache, "mapping.first_iters=1", f"mapping.color_loss={norm}")
    system = SlamSystem(cfg, "cpu")
    seen = []
    ray_loss = system.nmap.ray_loss

    def spy(*args, color_norm="l1", **kwargs):
        seen.append(color_norm)
        return ray_loss(*args, color_norm=color_norm, **kwargs)

    monkeypatch.setattr(system.nmap, "ray_loss", spy)
    ds = make_dataset(cfg.data)
    system.process(ds[0])
    assert seen == [norm]  # the one mapping iteration of the first frame
    seen.clear()
    system.tracker.track(system.nmap, system.to_device(ds[1]), system.last_pose)
    assert seen and set(seen) == {"l1"}


def test_the_refinement_length_follows_the_keyframes_pixels():
    """mapping.final_visits: steps enough to draw each kept keyframe pixel that often, at most
    mapping.final_iters; 0 keeps final_iters whatever the keyframes."""
    from types import SimpleNamespace

    from neuv_slam.config import MappingConfig
    from neuv_slam.slam.mapper import Mapper

    mapper = Mapper.__new__(Mapper)  # only the keyframes and the config matter here
    mapper.cfg = MappingConfig(rays=2048, final_iters=1500, final_visits=76.0, final_share=0.0)
    mapper.mapped_frames = 3
    kept = int(0.05 * 640 * 480)
    mapper.keyframes = [SimpleNamespace(u=torch.zeros(kept))]
    assert mapper.refinement_steps() == 570  # ceil(76 * 15360 / 2048)
    mapper.keyframes *= 2
    assert mapper.refinement_steps() == 1140
    mapper.keyframes *= 4
    assert mapper.refinement_steps() == 1500  # the cap
    mapper.cfg.final_visits = 0
    mapper.keyframes = mapper.keyframes[:1]
    assert mapper.refinement_steps() == 1500


def test_the_refinement_is_no_longer_than_the_runs_mapping():
    """mapping.final_share: at most final_share x mapping.iters steps per mapped frame; a
    checkpoint from before the count (mapped_frames None) is not bounded by it."""
    from types import SimpleNamespace

    from neuv_slam.config import MappingConfig
    from neuv_slam.slam.mapper import Mapper

    mapper = Mapper.__new__(Mapper)
    mapper.cfg = MappingConfig(rays=2048, iters=15, final_iters=1500, final_visits=76.0)
    mapper.keyframes = [SimpleNamespace(u=torch.zeros(int(0.05 * 640 * 480)))]
    mapper.mapped_frames = 3
    assert mapper.refinement_steps() == 45  # 1.0 x 15 x 3, under the visits' 570
    mapper.mapped_frames = 100
    assert mapper.refinement_steps() == 570  # now the visits bound
    mapper.cfg.final_share = 0.5
    mapper.mapped_frames = 20
    assert mapper.refinement_steps() == 150
    mapper.mapped_frames = None
    assert mapper.refinement_steps() == 570


def test_mapped_frames_count_and_survive_a_checkpoint(tmp_path_factory):
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory), "data.max_frames=3")
    ds = make_dataset(cfg.data)
    system = SlamSystem(cfg, "cpu")
    for i in range(3):
        system.mapper.step(system.to_device(ds[i]), torch.as_tensor(ds[i].c2w_gt).float())
    assert system.mapper.mapped_frames == 3
    again = SlamSystem(cfg, "cpu")
    again.mapper.load_state_dict(system.mapper.state_dict())
    assert again.mapper.mapped_frames == 3


def test_a_frame_over_the_voxel_cap_is_not_integrated_nor_mapped(tmp_path_factory, caplog):
    """map.max_new_voxels: a frame that would allocate more is left out with a warning naming it:
    the map, the field and the keyframes stay as they were; its pose comes back unchanged."""
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory), "map.max_new_voxels=50")
    ds = make_dataset(cfg.data)
    system = SlamSystem(cfg, "cpu")
    frame = ds[0]
    before = {k: v.clone() for k, v in system.nmap.field.state_dict().items()}
    c2w = torch.as_tensor(frame.c2w_gt).float()
    with caplog.at_level("WARNING", logger="neuv_slam"):
        out = system.mapper.step(system.to_device(frame), c2w)
    assert torch.equal(out, c2w) and not system.mapper.keyframes
    assert system.nmap.hmv.num_sparse == system.nmap.hmv.num_dense == 0
    for k, v in system.nmap.field.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert re.search(
        r"frame 0 not integrated .* \d+ new voxels, more than map.max_new_voxels = 50", caplog.text
    )


def test_pixel_pool_lists_the_valid_pixels_inside_the_border():
    g = torch.Generator().manual_seed(0)
    valid = torch.rand(12, 16, generator=g) > 0.3
    for border, kept in ((0, 0), (2, 2), (9, 3)):  # 9 is capped at a quarter of 12
        expected = [
            r * 16 + c
            for r in range(12)
            for c in range(16)
            if valid[r, c] and kept <= r < 12 - kept and kept <= c < 16 - kept
        ]
        pool = pixel_pool(valid, border)
        assert pool.tolist() == expected
        u, v = draw_pixels(pool, 16, 50, torch.Generator().manual_seed(1))
        assert torch.equal(
            torch.stack([u, v]),
            torch.stack(sample_pixels(valid, 50, border, torch.Generator().manual_seed(1))),
        )
        assert all(r * 16 + c in expected for r, c in zip(v.tolist(), u.tolist(), strict=True))
    with pytest.raises(ValueError, match="no pixel with valid depth"):
        pixel_pool(torch.zeros(4, 4, dtype=torch.bool), 0)


def test_a_frame_made_for_tracking_only_cannot_be_integrated(tmp_path_factory):
    """to_device(edges=False) (the tracker process's frames) skips the Canny edges, which only
    integration reads; integrating such a frame is an error naming it, not a map without dense
    voxels."""
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory))
    system = SlamSystem(cfg, "cpu")
    frame = make_dataset(cfg.data)[2]
    tracked_only, full = system.to_device(frame, edges=False), system.to_device(frame)
    assert tracked_only.edge is None and bool(full.edge.any())
    assert torch.equal(tracked_only.depth, full.depth) and torch.equal(tracked_only.rgb, full.rgb)
    with pytest.raises(ValueError, match="frame 2: made without its edges"):
        system.mapper.step(tracked_only, torch.as_tensor(frame.c2w_gt).float())
    assert system.nmap.hmv.num_vertices == 0
