"""make_tables on tiny fake run folders: exact Markdown, seed statistics, variants, errors."""

from __future__ import annotations

import importlib.util
import json
import statistics
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from neuv_slam.config import load_config, save_config
from neuv_slam.datasets import make_dataset
from neuv_slam.experiments.tables import (
    build_tables,
    discover_runs,
    load_run,
    to_latex,
    to_markdown,
)
from neuv_slam.metrics.lpips import lpips_available
from neuv_slam.metrics.reconstruction import cull_mesh, reconstruction_metrics
from neuv_slam.metrics.trajectory import write_matrices, write_tum

REPO = Path(__file__).resolve().parents[1]


def fake_run(
    path: Path, scene: str, seed: int, metrics: dict, overrides=(), complete: bool = True
) -> Path:
    """A run folder as the pipeline writes it: the resolved config (real writer) + metrics.json."""
    path.mkdir(parents=True)
    cfg = load_config(REPO / f"configs/replica/{scene}.yaml", [f"seed={seed}", *overrides])
    cfg.output.dir = str(path)
    save_config(cfg, path / "config.yaml", extra={"git_commit": "abc1234"})
    (path / "metrics.json").write_text(json.dumps({**metrics, "complete": complete}))
    return path


def metrics(rmse: float, psnr: float | None = 30.0, lpips=None, acc: float | None = None) -> dict:
    out = {
        "frames": 20,
        "ate": {
            "rmse_cm": rmse,
            "mean_cm": rmse * 0.5,
            "median_cm": rmse * 0.25,
            "protocol": "P-ate",
        },
        "timing": {"tracking_ms_per_iter": 25.0, "mapping_ms_per_iter": 22.5, "fps": 1.25},
        "memory": {"decoder_mb": 0.15, "embedding_mb": 1.29},
    }
    if psnr is not None:
        out["rendering"] = {"psnr": psnr, "ssim": 0.875, "lpips": lpips, "protocol": "P-render"}
    if acc is not None:
        out["reconstruction"] = {
            "acc_cm": acc,
            "comp_cm": acc + 1,
            "comp_ratio_pct": 90.0,
            "protocol": "P-rec",
        }
    return out


def tables_md(paths) -> str:
    return to_markdown(build_tables([load_run(p) for p in discover_runs(paths)]))


EXPECTED_TWO_RUNS = """\
### Tracking (ATE): replica

| Method | Metric | room0 | room1 | Avg. |
|---|---|---:|---:|---:|
| Ours | RMSE [cm] ↓ | 1.00 | 2.00 | 1.50 |
|  | Mean [cm] ↓ | 0.50 | 1.00 | 0.75 |
|  | Median [cm] ↓ | 0.25 | 0.50 | 0.38 |

- Mean over 1 seed(s) per cell; Avg. = mean of the scene means.
- Protocol: P-ate
- Commit: abc1234.

### Reconstruction: replica

| Method | Metric | room0 | room1 | Avg. |
|---|---|---:|---:|---:|
| Ours | Acc. [cm] ↓ | 2.00 | - | - |
|  | Comp. [cm] ↓ | 3.00 | - | - |
|  | Comp. Ratio [<5cm %] ↑ | 90.00 | - | - |

- Mean over 1 seed(s) per cell; Avg. = mean of the scene means.
- Protocol: P-rec
- Commit: abc1234.

### Rendering: replica

| Method | Metric | room0 | room1 | Avg. |
|---|---|---:|---:|---:|
| Ours | PSNR [dB] ↑ | 30.00 | 28.00 | 29.00 |
|  | SSIM ↑ | 0.875 | 0.875 | 0.875 |
|  | MS-SSIM ↑ | - | - | - |
|  | LPIPS ↓ | n/a | 0.200 | - |
|  | Depth L1 [cm] ↓ | - | - | - |

- Mean over 1 seed(s) per cell; Avg. = mean of the scene means.
- Protocol: P-render
- Commit: abc1234.

### Time per iteration: replica

| Method | Metric | room0 | room1 | Avg. |
|---|---|---:|---:|---:|
| Ours | Tracking [ms] ↓ | 25.0 | 25.0 | 25.0 |
|  | Mapping [ms] ↓ | 22.5 | 22.5 | 22.5 |
|  | FPS ↑ | 1.25 | 1.25 | 1.25 |

- Mean over 1 seed(s) per cell; Avg. = mean of the scene means.
- Device: cpu.
- Commit: abc1234.

### Memory: replica

| Method | Metric | room0 | room1 | Avg. |
|---|---|---:|---:|---:|
| Ours | Decoder [MB] ↓ | 0.150 | 0.150 | 0.150 |
|  | Embedding [MB] ↓ | 1.290 | 1.290 | 1.290 |

- Mean over 1 seed(s) per cell; Avg. = mean of the scene means.
- Commit: abc1234.
"""


def test_two_runs_give_the_expected_markdown(tmp_path):
    # room1 listed first: columns follow the paper's scene order, not the order of the folders.
    fake_run(tmp_path / "b", "room1", 0, metrics(2.0, psnr=28.0, lpips=0.2))
    fake_run(tmp_path / "a", "room0", 0, metrics(1.0, psnr=30.0, lpips=None, acc=2.0))
    assert tables_md([tmp_path / "b", tmp_path / "a"]) == EXPECTED_TWO_RUNS


def test_cli_writes_markdown_latex_and_json(tmp_path):
    fake_run(tmp_path / "runs/b", "room1", 0, metrics(2.0, psnr=28.0, lpips=0.2))
    fake_run(tmp_path / "runs/a", "room0", 0, metrics(1.0, psnr=30.0, lpips=None, acc=2.0))
    out = tmp_path / "tables"
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts/make_tables.py"),
            str(tmp_path / "runs"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "tables.md").read_text() == EXPECTED_TWO_RUNS
    tex = (out / "tables.tex").read_text()
    assert r"Ours & RMSE [cm] $\downarrow$ & 1.00 & 2.00 & 1.50 \\" in tex
    assert r"Comp. Ratio [\textless{}5cm \%] $\uparrow$" in tex
    assert tex.count(r"\begin{table}") == tex.count(r"\end{table}") == 5
    data = json.loads((out / "tables.json").read_text())
    assert [t["key"] for t in data["tables"]][:2] == ["tracking", "reconstruction"]


def test_seeds_give_mean_and_sample_std(tmp_path):
    values = [1.0, 1.5, 2.5]
    for seed, v in enumerate(values):
        fake_run(tmp_path / f"s{seed}", "room0", seed, metrics(v))
    md = tables_md([tmp_path])
    mean, std = statistics.fmean(values), statistics.stdev(values)
    assert f"| Ours | RMSE [cm] ↓ | {mean:.2f} ± {std:.2f} | {mean:.2f} |" in md
    assert "Mean over 3 seed(s) per cell (± sample std)" in md
    tex = to_latex(build_tables([load_run(p) for p in discover_runs([tmp_path])]))
    assert rf"{mean:.2f} $\pm$ {std:.2f}" in tex


def test_varied_config_key_groups_runs_into_an_ablation(tmp_path):
    """Canny sweep: two settings x two seeds on room0; the varied keys come from the configs."""
    rmse = {(30, 60): [0.7, 0.9], (50, 100): [1.0, 1.2]}
    for (lo, hi), vals in rmse.items():
        for seed, v in enumerate(vals):
            sets = [f"map.canny_low={lo}", f"map.canny_high={hi}"]
            fake_run(tmp_path / f"{lo}_{hi}/seed{seed}", "room0", seed, metrics(v), sets)
    md = tables_md([tmp_path])
    assert "- Variants differ in: map.canny_low, map.canny_high." in md
    # Best setting in bold; the worse one plain; timing ties are not bold.
    assert "| canny_low=30, canny_high=60 | RMSE [cm] ↓ | **0.80 ± 0.14** | **0.80** |" in md
    assert "| canny_low=50, canny_high=100 | RMSE [cm] ↓ | 1.10 ± 0.14 | 1.10 |" in md
    assert "**25.0" not in md
    ablation = md[md.index("### Ablation over map.canny_low, map.canny_high: replica") :]
    assert (
        "| Scenes | Metric | canny_low=30, canny_high=60 | canny_low=50, canny_high=100 |"
        in ablation
    )
    assert "| room0 | RMSE [cm] ↓ | **0.80 ± 0.14** | 1.10 ± 0.14 |" in ablation


def test_discovery_skips_underscore_folders_and_duplicates_are_errors(tmp_path):
    fake_run(tmp_path / "room0/seed0", "room0", 0, metrics(1.0))
    fake_run(tmp_path / "_stale/room0/seed0.0", "room0", 0, metrics(9.0), complete=False)
    assert discover_runs([tmp_path]) == [tmp_path / "room0/seed0"]
    fake_run(tmp_path / "again/seed0", "room0", 0, metrics(1.1))
    with pytest.raises(ValueError, match="same dataset, scene, settings and seed 0"):
        tables_md([tmp_path])


def test_incomplete_or_malformed_runs_raise_naming_the_file(tmp_path):
    run = fake_run(tmp_path / "r", "room0", 0, metrics(1.0), complete=False)
    with pytest.raises(ValueError, match=r"r/metrics.json.*not complete"):
        load_run(run)
    assert load_run(run, require_complete=False).scene == "room0"
    (run / "metrics.json").write_text(json.dumps({"complete": True, "ate": {"rmse_cm": "x"}}))
    with pytest.raises(ValueError, match=r"ate.rmse_cm = 'x' is not a finite number"):
        tables_md([run])
    (run / "config.yaml").write_text("seed: 0\n")
    with pytest.raises(ValueError, match=r"config.yaml: key 'data.dataset' missing"):
        load_run(run)


# ---------------------------------------------------------------------------------------------------
# scripts/eval_run.py on a fake run of the built-in scene (tiny), feeding the tables.


def _script(name: str):
    """A script of scripts/ imported as a module."""
    spec = importlib.util.spec_from_file_location(name, REPO / f"scripts/{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _options(ev, argv: list[str]):
    """scripts/eval_run.py's options from its command line (the run folder first)."""
    return ev.EvalOptions.from_args(ev.build_parser().parse_args(argv))


class FakeState:
    """Stands in for neuv_slam.runs.folder.RunState: renders frame i as 0.9 x its colour and
    its depth + 2 cm, where i is the frame whose estimated pose it is asked for."""

    def __init__(self, dataset, est, keyframes):
        self.dataset, self.est, self.keyframe_indices = dataset, est, keyframes
        self.calls = []

    def render(self, c2w, intrinsics):
        assert c2w.dtype == torch.float32 and intrinsics == self.dataset.intrinsics
        i = int(np.argmin(np.abs(self.est - c2w.double().numpy()).sum(axis=(1, 2))))
        self.calls.append(i)
        frame = self.dataset[i]
        depth = np.where(frame.depth > 0, frame.depth + 0.02, 0.0)
        return torch.from_numpy(0.9 * frame.rgb), torch.from_numpy(depth).float()


@pytest.fixture
def synthetic_run(tmp_path):
    """A run folder of 11 frames of the built-in scene at 64x48: est = GT + known x offsets.

    Returns (run folder, dataset, estimated poses (N, 4, 4), offsets (N,) metres)."""
    sets = [
        "data.synthetic.n_frames=11",
        "data.synthetic.width=64",
        "data.synthetic.height=48",
        "data.synthetic.hole_fraction=0.2",
        f"data.synthetic.cache_dir={tmp_path / 'cache'}",
    ]
    cfg = load_config(REPO / "configs/demo.yaml", sets)
    ds = make_dataset(cfg.data)
    run = tmp_path / "run"
    run.mkdir()
    save_config(cfg, run / "config.yaml", extra={"git_commit": "abc1234"})
    gt = np.stack([ds.gt_pose(i) for i in range(len(ds))])
    est = gt.copy()
    offsets = np.where(np.arange(len(ds)) % 2 == 0, 0.01, 0.03)  # metres along world x
    est[:, 0, 3] += offsets
    write_matrices(run / "traj_est.txt", est)
    write_tum(run / "traj_est.tum", ds.timestamps, est)
    write_tum(run / "traj_gt.tum", ds.timestamps, gt)
    # The "reconstruction" is the GT surface, finely tessellated as a marching-cubes mesh is.
    gt_mesh = trimesh.load(ds.mesh_path, force="mesh")
    v, f = trimesh.remesh.subdivide_to_size(gt_mesh.vertices, gt_mesh.faces, 0.2, max_iter=16)
    trimesh.Trimesh(v, f).export(run / "mesh.ply")
    (run / "checkpoint.pt").write_bytes(b"")
    pipeline = {"complete": True, "frames": len(ds), "timing": {"fps": 2.0}, "memory": {"x": 1}}
    (run / "metrics.json").write_text(json.dumps(pipeline))
    return run, ds, est, offsets


def test_eval_run_metrics_merge_and_feed_the_tables(synthetic_run):
    run, ds, est, offsets = synthetic_run
    ev = _script("eval_run")
    state = FakeState(ds, est, keyframes=[0, 5])
    argv = [str(run), "--align", "none", "--every", "5", "--no-keyframes", "--mask-invalid-depth"]
    argv += [
        "--recon-points",
        "20000",
        "--cull",
        "frustum",
        "--cull-max-edge",
        "0.2",
        "--images",
        "1",
    ]
    out = ev.evaluate(run, _options(ev, argv), load_state=lambda d, device: state)
    m = json.loads((run / "metrics.json").read_text())
    # Merged: the pipeline's keys are untouched, eval's are added, the eval marker comes last.
    assert m["complete"] is True and m["timing"] == {"fps": 2.0} and m["memory"] == {"x": 1}
    assert m["eval"]["complete"] is True and list(m)[-1] == "eval"
    # Called from Python: no command line to record, the parsed options instead.
    assert m["eval"]["command"] is None and m["eval"]["options"]["every"] == 5
    # ATE without alignment is the known offset pattern (1 cm / 3 cm): closed forms.
    cm = offsets * 100
    assert m["ate"]["rmse_cm"] == pytest.approx(np.sqrt(np.mean(cm**2)), abs=1e-6)
    assert m["ate"]["median_cm"] == pytest.approx(np.median(cm), abs=1e-6)
    assert m["ate"]["gt_source"].startswith("traj_gt.tum")
    assert m["rpe"]["trans_rmse_cm"] == pytest.approx(2.0, abs=1e-6)
    # Reconstruction: the GT surface against the GT mesh, both culled with the GT cameras: only the
    # sampling floor remains (20k points on the ~40 m2 seen: about 1.6 cm), the same both ways.
    r = m["reconstruction"]
    assert r["acc_cm"] < 2.5 and r["comp_cm"] < 2.5 and r["comp_ratio_pct"] > 99
    assert r["acc_cm"] == pytest.approx(r["comp_cm"], rel=0.1)
    assert r["cull_poses"] == "ground truth" and "frustum" in r["protocol"]
    assert r["cull_gt"]["faces_kept"] < r["cull_gt"]["faces_before"]
    # Rendering: frames 0, 5, 10 minus keyframes 0 and 5; PSNR over valid-depth pixels of a
    # 0.9 x colour rendering is 10 log10(1 / mean(0.01 rgb^2)) per frame (closed form).
    rend = m["rendering"]
    assert rend["frames"] == state.calls == [10] and rend["keyframes"] == "excluded"
    frame = ds[10]
    valid = frame.depth > 0
    assert 0 < valid.mean() < 1  # the holes make the mask matter
    expected = 10 * np.log10(1 / np.mean((0.1 * frame.rgb[valid].astype(np.float64)) ** 2))
    assert rend["psnr"] == pytest.approx(expected, abs=1e-3)
    assert rend["depth_l1_cm"] == pytest.approx(2.0, abs=1e-3)
    assert rend["ms_ssim"] is None and rend["ms_ssim_status"].startswith("unavailable")
    if lpips_available():
        assert rend["lpips_status"] == "ok" and rend["lpips"] > 0
    else:
        assert rend["lpips"] is None and rend["lpips_status"].startswith("unavailable")
    assert "every k-th processed frame (k = 5)" in rend["protocol"]
    assert "invalid input depth excluded" in rend["protocol"]
    img = cv2.imread(str(run / "plots/eval_render_000010.png"))
    assert img.shape == (2 * 48, 2 * 64, 3)
    assert out["rendering"]["psnr"] == rend["psnr"]
    md = tables_md([run])
    assert f"| Ours | PSNR [dB] ↑ | {expected:.2f} | {expected:.2f} |" in md
    assert f"| Ours | RMSE [cm] ↓ | {np.sqrt(np.mean(cm**2)):.2f} |" in md


def test_eval_run_culling_subdivides_large_faces(synthetic_run):
    """The GT mesh's walls are a few large triangles: culled by the all-vertices-seen rule without
    subdividing first, the seen parts of the walls vanish from the GT and Acc explodes."""
    run, ds, _, _ = synthetic_run
    ev = _script("eval_run")
    argv = [str(run), "--no-render", "--recon-points", "20000", "--cull", "frustum"]
    coarse = ev.evaluate(run, _options(ev, [*argv, "--cull-max-edge", "0"]))
    gt = np.stack([ds.gt_pose(i) for i in range(len(ds))])
    rec, _ = cull_mesh(trimesh.load(run / "mesh.ply", force="mesh"), gt, ds.intrinsics)
    ref, _ = cull_mesh(trimesh.load(ds.mesh_path, force="mesh"), gt, ds.intrinsics)
    direct = reconstruction_metrics(rec, ref, n_points=20000)
    assert coarse["reconstruction"]["acc_cm"] == direct["acc_cm"] > 5
    fine = ev.evaluate(run, _options(ev, [*argv, "--cull-max-edge", "0.2"]))
    assert fine["reconstruction"]["acc_cm"] < 2.5
    assert "subdivided to edges <= 20 cm" in fine["reconstruction"]["protocol"]


def test_eval_run_pairs_dataset_ground_truth_when_traj_gt_is_missing(synthetic_run):
    run, ds, est, offsets = synthetic_run
    (run / "traj_gt.tum").unlink()
    script = str(REPO / "scripts/eval_run.py")
    argv = [script, str(run), "--align", "none", "--no-render", "--recon-points", "2000"]
    proc = subprocess.run([sys.executable, *argv, "--cull", "none"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((run / "metrics.json").read_text())
    assert m["ate"]["gt_source"].startswith("dataset synthetic")
    assert m["ate"]["rmse_cm"] == pytest.approx(np.sqrt(np.mean((offsets * 100) ** 2)), abs=1e-6)
    assert "rendering" not in m
    # The command that reproduces it is the script's own argv, not whatever ran the process.
    assert m["eval"]["command"] == " ".join(["scripts/eval_run.py", *argv[1:], "--cull", "none"])
    # A trajectory from another sequence is refused, naming the pose.
    write_tum(run / "traj_est.tum", ds.timestamps + 0.5, est)
    ev = _script("eval_run")
    with pytest.raises(ValueError, match=r"pose 0 has timestamp 0\.500000"):
        ev.evaluate(run, _options(ev, argv[1:]))


def test_plot_convergence_draws_the_rising_curve(tmp_path):
    pc = _script("plot_convergence")
    run = tmp_path / "run"
    run.mkdir()
    entries = [{"wall_s": t, "psnr": 20 + t / 10, "frame": i} for i, t in enumerate((40, 0, 20))]
    (run / "convergence.json").write_text(json.dumps(entries))
    series = pc.read_convergence(run / "convergence.json")
    assert series[:, 0].tolist() == [0, 20, 40]  # sorted by time
    assert pc.main([str(run)]) == 0
    img = cv2.imread(str(run / "plots/convergence.png"))
    assert img.shape == (pc.H, pc.W, 3)
    # The curve's colour: its leftmost pixels sit lower in the image than its rightmost ones.
    ys, xs = np.nonzero((img == pc.PALETTE[0]).all(-1)[: pc.H - pc.BOTTOM, : pc.W - 220])
    assert ys[xs == xs.min()].mean() > ys[xs == xs.max()].mean()
    assert pc.nice_ticks(0, 40).tolist() == [0, 10, 20, 30, 40]
    for bad, match in [
        ({"wall_s": 1, "psnr": 20}, r"entry 0 is not \{wall_s, psnr, frame\}"),
        ({"wall_s": 1, "psnr": float("nan"), "frame": 0}, "entry 0 has a non-finite"),
    ]:
        (run / "convergence.json").write_text(json.dumps([bad]))
        with pytest.raises(ValueError, match=match):
            pc.read_convergence(run / "convergence.json")


def test_every_public_name_imports():
    import neuv_slam.experiments.tables as tables
    import neuv_slam.experiments.tables_format as tables_format

    for module in (tables, tables_format):
        assert all(hasattr(module, name) for name in module.__all__), module.__name__
