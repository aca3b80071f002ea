"""Timers measure known sleeps; memory figures agree with the kernel's and with hand-counted bytes."""

import sys
import time
from pathlib import Path

import pytest
import torch

from neuv_slam.metrics.timing import (
    StageTimer,
    Timer,
    module_mb,
    peak_memory_mb,
    peak_rss_mb,
    throughput,
)

# Sleeps never end early; on this shared machine they may end late, hence the loose upper bound.
LATE_MS = 40.0


def test_timer_measures_a_sleep():
    with Timer("cpu") as t:
        time.sleep(0.05)
    assert 50.0 <= t.ms < 50.0 + LATE_MS
    with pytest.raises(RuntimeError, match="before the timed block"):
        _ = Timer().ms


def test_stage_timer_counts_and_means():
    timer = StageTimer(torch.zeros(1))  # a CPU tensor selects perf_counter
    for _ in range(3):
        with timer.stage("tracking"):
            time.sleep(0.02)
    for _ in range(2):
        with timer.stage("mapping"):
            time.sleep(0.01)
    with pytest.raises(ZeroDivisionError), timer.stage("mapping"):
        time.sleep(0.03)
        _ = 1 / 0  # a block that raises is still timed
    s = timer.summary()
    assert s["tracking"]["count"] == 3 and s["mapping"]["count"] == 3
    track = timer.times_ms("tracking")
    assert all(20.0 <= ms < 20.0 + LATE_MS for ms in track)
    assert s["tracking"]["total_ms"] == pytest.approx(sum(track))
    assert s["tracking"]["mean_ms"] == pytest.approx(sum(track) / 3)
    assert s["tracking"]["median_ms"] == sorted(track)[1]
    mapping = timer.times_ms("mapping")
    assert s["mapping"]["max_ms"] == max(mapping) >= 30.0
    assert s["mapping"]["min_ms"] == min(mapping) >= 10.0
    with pytest.raises(KeyError, match="timed stages: \\['mapping', 'tracking'\\]"):
        timer.times_ms("meshing")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_events_time_gpu_work():
    x = torch.randn(2048, 2048, device="cuda")
    timer = StageTimer(x)
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(3):
        with timer.stage("matmul"):
            for _ in range(20):
                x = (x @ x).tanh()
    torch.cuda.synchronize()
    wall_ms = (time.perf_counter() - t0) * 1000
    # GPU time of the queued work: close to the synchronised wall time.
    s = timer.summary()["matmul"]
    assert s["count"] == 3 and s["min_ms"] > 0
    assert 0.5 * wall_ms <= s["total_ms"] <= 1.05 * wall_ms + 1.0
    assert peak_memory_mb(x)["cuda_max_allocated_mb"] >= x.numel() * 4 / 2**20


def test_throughput_labels_tracking_only_fps():
    out = throughput(100, 20.0, tracking_s=5.0)
    assert out["fps"] == 5.0 and out["tracking_only_fps"] == 20.0
    assert "tracking_only_fps" not in throughput(100, 20.0)
    with pytest.raises(ValueError):
        throughput(10, 0.0)


@pytest.mark.skipif(sys.platform != "linux", reason="VmHWM of /proc/self/status is Linux-only")
def test_peak_rss_agrees_with_the_kernel():
    hwm_kib = next(
        int(line.split()[1])
        for line in Path("/proc/self/status").read_text().splitlines()
        if line.startswith("VmHWM:")
    )
    assert peak_rss_mb() == pytest.approx(hwm_kib / 1024, abs=8.0)
    assert peak_memory_mb("cpu").keys() == {"peak_rss_mb"}


def test_module_mb_counts_parameters_and_buffers_once():
    lin = torch.nn.Linear(1000, 250)  # (250 * 1000 + 250) float32
    bn = torch.nn.BatchNorm1d(250)  # weight, bias, running mean / var (float32), step (int64)
    expected = ((250 * 1000 + 250) * 4 + 4 * 250 * 4 + 8) / 2**20
    model = torch.nn.Sequential(lin, bn)
    assert module_mb(model) == pytest.approx(expected)
    shared = torch.zeros(2**18, dtype=torch.float64)  # exactly 2 MiB
    assert module_mb({"a": shared, "b": [shared, torch.zeros(2**18, dtype=torch.float16)]}) == 2.5
    assert module_mb(p for p in lin.parameters()) == pytest.approx((250 * 1000 + 250) * 4 / 2**20)
    with pytest.raises(ValueError, match="cannot measure a float"):
        module_mb([1.0])
