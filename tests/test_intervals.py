"""The flat-list helpers of render.intervals against plain loops (the intervals themselves are
checked against a fine march in tests/test_sampling.py)."""

import torch

from neuv_slam.render.intervals import row_columns, run_ends, to_rows


def test_run_ends_match_a_loop():
    g = torch.Generator().manual_seed(0)
    for n in (0, 1, 2, 7, 50):
        go_on = torch.rand(max(n - 1, 0), generator=g) < 0.6
        first, last = run_ends(go_on, n)
        ref_first = [i for i in range(n) if i == 0 or not bool(go_on[i - 1])]
        ref_last = [i for i in range(n) if i == n - 1 or not bool(go_on[i])]
        assert first.tolist() == ref_first and last.tolist() == ref_last


def test_row_columns_and_to_rows_match_a_loop():
    g = torch.Generator().manual_seed(1)
    n_rays = 6
    ray = torch.sort(torch.randint(0, n_rays, (25,), generator=g)).values
    ray = ray[ray != 2]  # a ray without entries
    col, width = row_columns(ray, torch.bincount(ray, minlength=n_rays))
    counts = [int((ray == r).sum()) for r in range(n_rays)]
    assert width == max(counts)
    seen = [0] * n_rays
    for i, r in enumerate(ray.tolist()):
        assert int(col[i]) == seen[r]
        seen[r] += 1
    x = torch.arange(ray.numel(), dtype=torch.float64) + 0.5
    rows = to_rows(x, ray * width + col, (n_rays, width), -1.0)
    for r in range(n_rays):
        mine = x[ray == r].tolist()
        assert rows[r].tolist() == mine + [-1.0] * (width - len(mine))
    empty = torch.zeros(0, dtype=torch.int64)
    empty_col, empty_width = row_columns(empty, empty)
    assert empty_col.numel() == 0 and empty_width == 0
