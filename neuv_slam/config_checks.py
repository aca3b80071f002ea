"""Range and consistency checks of a resolved config: each failure is a ConfigError naming the
key, what was expected and what was given (neuv_slam.config.load_config runs them)."""

from __future__ import annotations

import importlib.util
import re
from typing import Any

from neuv_slam.config_schema import Config
from neuv_slam.typed_yaml import ConfigError

__all__ = ["validate"]

_DEVICE_RE = re.compile(r"^(cpu|cuda(:\d+)?|mps)$")


def check(ok: bool, key: str, expected: str, value: Any) -> None:
    """ConfigError "KEY: expected EXPECTED, got VALUE" unless ok."""
    if not ok:
        raise ConfigError(f"{key}: expected {expected}, got {value!r}")


def validate(cfg: Config) -> None:
    """Every check below, section by section."""
    for part in (_top, _data, _model, _optimisation, _outputs):
        part(cfg)


def _top(cfg: Config) -> None:
    for key, dev in [
        ("device", cfg.device),
        ("tracking.device", cfg.tracking.device),
        ("mapping.device", cfg.mapping.device),
    ]:
        if dev is not None:
            check(bool(_DEVICE_RE.match(dev)), key, "cpu, cuda, cuda:N or mps", dev)
    check(0 <= cfg.seed < 2**64, "seed", "an integer in [0, 2**64)", cfg.seed)
    # The name becomes a folder under outputs/: it must stay one folder there.
    check(
        ".." not in cfg.name and not re.search(r"[/\\]", cfg.name),
        "name",
        "a plain folder name (no '..', no path separator)",
        cfg.name,
    )


def _data(cfg: Config) -> None:
    d = cfg.data
    check(d.start >= 0, "data.start", ">= 0", d.start)
    check(d.stride >= 1, "data.stride", ">= 1", d.stride)
    check(d.max_frames == -1 or d.max_frames >= 1, "data.max_frames", "-1 or >= 1", d.max_frames)
    check(d.downscale >= 1, "data.downscale", ">= 1", d.downscale)
    for name in ("fx", "fy", "depth_scale"):
        value = getattr(d, name)
        check(value is None or value > 0, f"data.{name}", "> 0 or null", value)
    check(d.max_depth >= 0, "data.max_depth", ">= 0 (0 = keep all)", d.max_depth)
    check(d.crop_edge >= 0, "data.crop_edge", ">= 0", d.crop_edge)
    check(d.max_time_diff > 0, "data.max_time_diff", "> 0 seconds", d.max_time_diff)
    check(
        d.distortion is None or len(d.distortion) in (4, 5, 8),
        "data.distortion",
        "4, 5 or 8 OpenCV coefficients (k1 k2 p1 p2 [k3 ...])",
        d.distortion,
    )
    check(d.prefetch >= 0, "data.prefetch", ">= 0", d.prefetch)
    r = d.rosbag
    check(
        not (r.pose_topic and r.gt_file),
        "data.rosbag.gt_file",
        "empty when data.rosbag.pose_topic is set (one source of ground truth)",
        r.gt_file,
    )
    s = d.synthetic
    check(s.n_frames >= 1, "data.synthetic.n_frames", ">= 1", s.n_frames)
    check(
        s.width >= 8 and s.height >= 8, "data.synthetic.width/height", ">= 8", (s.width, s.height)
    )
    check(0 < s.fov_deg < 180, "data.synthetic.fov_deg", "in (0, 180)", s.fov_deg)
    check(s.depth_noise >= 0, "data.synthetic.depth_noise", ">= 0", s.depth_noise)
    check(0 <= s.hole_fraction < 1, "data.synthetic.hole_fraction", "in [0, 1)", s.hole_fraction)


def _model(cfg: Config) -> None:
    check(cfg.map.voxel_size > 0, "map.voxel_size", "> 0 metres", cfg.map.voxel_size)
    check(cfg.map.point_stride >= 1, "map.point_stride", ">= 1", cfg.map.point_stride)
    check(cfg.map.initial_capacity >= 1, "map.initial_capacity", ">= 1", cfg.map.initial_capacity)
    check(cfg.map.max_new_voxels >= 0, "map.max_new_voxels", ">= 0", cfg.map.max_new_voxels)
    check(cfg.render.step_size > 0, "render.step_size", "> 0", cfg.render.step_size)
    check(cfg.render.truncation > 0, "render.truncation", "> 0 metres", cfg.render.truncation)
    check(cfg.render.max_samples >= 1, "render.max_samples", ">= 1", cfg.render.max_samples)
    check(cfg.render.max_depth > 0, "render.max_depth", "> 0 metres", cfg.render.max_depth)
    for name in ("feature_dim", "decoder_hidden", "decoder_layers"):
        value = getattr(cfg.field, name)
        check(value >= 1, f"field.{name}", ">= 1", value)


def _optimisation(cfg: Config) -> None:
    for section, names in [("tracking", ("iters", "rays")), ("mapping", ("rays", "every"))]:
        for name in names:
            value = getattr(getattr(cfg, section), name)
            check(value >= 1, f"{section}.{name}", ">= 1", value)
    for name in ("iters", "final_iters"):
        value = getattr(cfg.mapping, name)
        check(value >= 0, f"mapping.{name}", ">= 0", value)
    check(cfg.mapping.window >= 1, "mapping.window", ">= 1", cfg.mapping.window)
    check(
        cfg.mapping.final_visits >= 0,
        "mapping.final_visits",
        ">= 0 (0 = always final_iters)",
        cfg.mapping.final_visits,
    )
    check(
        cfg.mapping.final_share >= 0,
        "mapping.final_share",
        ">= 0 (0 = no bound by the run's length)",
        cfg.mapping.final_share,
    )
    for name in ("lr_field", "lr_feature", "lr_decoder", "lr_pose"):
        value = getattr(cfg.mapping, name)
        check(value >= 0, f"mapping.{name}", ">= 0 (0 = frozen)", value)
    t = cfg.tracking
    for name in ("lr", "lr_rot"):
        check(getattr(t, name) > 0, f"tracking.{name}", "> 0", getattr(t, name))
    check(0 < t.lr_final <= 1, "tracking.lr_final", "in (0, 1]", t.lr_final)
    check(0 <= t.beta1 < 1, "tracking.beta1", "in [0, 1)", t.beta1)
    check(t.damping >= 0, "tracking.damping", ">= 0", t.damping)
    check(0 <= t.stall_tol < 1, "tracking.stall_tol", "in [0, 1) (0 = off)", t.stall_tol)
    check(t.sdf_iters >= 0, "tracking.sdf_iters", ">= 0 (0 = off)", t.sdf_iters)
    check(t.sdf_points >= 1, "tracking.sdf_points", ">= 1", t.sdf_points)
    check(
        t.resample_m >= 0, "tracking.resample_m", ">= 0 metres (0 = every iteration)", t.resample_m
    )
    check(
        t.lost_loss_factor >= 0, "tracking.lost_loss_factor", ">= 0 (0 = off)", t.lost_loss_factor
    )
    check(t.lost_resid_factor >= 0, "tracking.lost_resid_factor", ">= 0", t.lost_resid_factor)
    check(0 <= t.min_hits <= 1, "tracking.min_hits", "in [0, 1]", t.min_hits)
    for name in ("max_step_m", "max_step_deg"):
        check(getattr(t, name) > 0, f"tracking.{name}", "> 0", getattr(t, name))
    check(
        t.model_start == "off" or importlib.util.find_spec("open3d") is not None,
        "tracking.model_start",
        "off, or the open3d package to be installed (pip install open3d-cpu, or the eval extra)",
        t.model_start,
    )
    check(cfg.slam.max_lag >= 1, "slam.max_lag", ">= 1", cfg.slam.max_lag)
    check(
        cfg.loss.depth_noise_power >= 0,
        "loss.depth_noise_power",
        ">= 0 (0 = off)",
        cfg.loss.depth_noise_power,
    )


def _viewer(cfg: Config) -> None:
    o = cfg.output
    for name in ("viewer_render_every", "viewer_voxels_every"):
        check(getattr(o, name) >= 0, f"output.{name}", ">= 0 (0 = never)", getattr(o, name))
    if o.viewer == "off" and not o.rerun_file:
        return
    key = "output.viewer" if o.viewer != "off" else "output.rerun_file"
    value = o.viewer if o.viewer != "off" else o.rerun_file
    # The viewer is called from the sequential loop only.
    check(cfg.slam.mode == "sequential", key, "off / empty with slam.mode=multiprocess", value)
    check(
        importlib.util.find_spec("rerun") is not None,
        key,
        "the rerun-sdk package to be installed (pip install 'neuv-slam[viewer]')",
        value,
    )


def _outputs(cfg: Config) -> None:
    _viewer(cfg)
    check(cfg.output.mesh_spacing > 0, "output.mesh_spacing", "> 0 metres", cfg.output.mesh_spacing)
    # The mesh lattice is the dense one (voxel_size / 2) even with map.multires=false; checked here
    # so a bad pair fails at start-up, not after the whole run.
    dense = cfg.map.voxel_size / 2
    steps = round(dense / cfg.output.mesh_spacing)
    check(
        steps >= 1 and abs(steps * cfg.output.mesh_spacing - dense) <= 1e-6 * dense,
        "output.mesh_spacing",
        f"a divisor of the dense voxel edge map.voxel_size / 2 = {dense:g} m",
        cfg.output.mesh_spacing,
    )
    check(
        cfg.eval.same_volume_every >= 0,
        "eval.same_volume_every",
        ">= 0 (0 = off)",
        cfg.eval.same_volume_every,
    )
    check(cfg.eval.render_every >= 1, "eval.render_every", ">= 1", cfg.eval.render_every)
    check(
        cfg.eval.convergence_every_s >= 0,
        "eval.convergence_every_s",
        ">= 0 seconds (0 = off)",
        cfg.eval.convergence_every_s,
    )
    # The convergence renders run inside the sequential loop; the two-process pipeline has none
    # (same_volume_every is allowed there: metrics.json then says "not measured" and why).
    check(
        cfg.slam.mode == "sequential" or cfg.eval.convergence_every_s == 0,
        "eval.convergence_every_s",
        "0 with slam.mode=multiprocess (the convergence renders exist in sequential mode only)",
        cfg.eval.convergence_every_s,
    )
