"""Metrics: trajectory, reconstruction and rendering metrics, timing and memory (pure functions).

Every metric follows the NICE-SLAM conventions (../shared/DESIGN.md, section 2) and reports the
protocol it used.
"""

from neuv_slam.metrics.image import MS_SSIM_WEIGHTS, ms_ssim, psnr, ssim
from neuv_slam.metrics.lpips import (
    LPIPS_INSTALL,
    AlexLPIPS,
    LPIPSUnavailable,
    load_lpips_weights,
    lpips,
    lpips_available,
    lpips_weights_path,
)
from neuv_slam.metrics.reconstruction import (
    cull_mesh,
    icp_align,
    observed_vertex_mask,
    point_metrics,
    reconstruction_metrics,
    sample_surface,
)
from neuv_slam.metrics.timing import (
    StageTimer,
    Timer,
    module_mb,
    peak_memory_mb,
    peak_rss_mb,
    throughput,
)
from neuv_slam.metrics.trajectory import (
    ate,
    ate_time_offsets,
    interpolate_poses,
    read_matrices,
    read_tum,
    rpe,
    umeyama_rigid,
    write_matrices,
    write_tum,
)

__all__ = [
    "LPIPS_INSTALL",
    "MS_SSIM_WEIGHTS",
    "AlexLPIPS",
    "LPIPSUnavailable",
    "StageTimer",
    "Timer",
    "ate",
    "ate_time_offsets",
    "cull_mesh",
    "icp_align",
    "interpolate_poses",
    "load_lpips_weights",
    "lpips",
    "lpips_available",
    "lpips_weights_path",
    "module_mb",
    "ms_ssim",
    "observed_vertex_mask",
    "peak_memory_mb",
    "peak_rss_mb",
    "point_metrics",
    "psnr",
    "read_matrices",
    "read_tum",
    "reconstruction_metrics",
    "rpe",
    "sample_surface",
    "ssim",
    "throughput",
    "umeyama_rigid",
    "write_matrices",
    "write_tum",
]
