"""The convergence recorder: render times on the period, and its points kept across --resume."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np

from neuv_slam.config import Config
from neuv_slam.runs import monitors


def test_convergence_points_follow_the_period_and_survive_resume(tmp_path, monkeypatch):
    rendered = []

    def fake_psnr(system, pose, frame):
        rendered.append(frame.index)
        return 20.0 + len(rendered)

    monkeypatch.setattr(monitors, "_view_psnr", fake_psnr)
    cfg = Config()
    cfg.eval.convergence_every_s = 2.0
    view = [SimpleNamespace(index=0, c2w_gt=np.eye(4))]
    conv = monitors.Convergence(cfg, view, tmp_path)
    for wall in (1.0, 2.5, 3.9, 4.1, 9.0):
        conv.maybe_render(None, wall)
    want = [(2.5, 21.0), (4.1, 22.0), (9.0, 23.0)]
    assert [(p["wall_s"], p["psnr"]) for p in conv.points] == want
    assert conv.next == 10.0

    # Stopped at 9.5 s of run time and resumed: the points so far stay, the period continues.
    again = monitors.Convergence(cfg, view, tmp_path, wall_before=9.5)
    assert again.points == conv.points and again.next == 10.0
    again.maybe_render(None, 9.8)
    again.maybe_render(None, 10.3)
    saved = json.loads((tmp_path / "convergence.json").read_text())
    assert [(p["wall_s"], p["psnr"]) for p in saved] == [*want, (10.3, 24.0)]
    assert all(p["frame"] == 0 for p in saved)

    # A fresh run in the same folder (no resume) starts a new curve.
    assert monitors.Convergence(cfg, view, tmp_path).points == []
