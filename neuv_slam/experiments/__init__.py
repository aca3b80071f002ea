"""Experiments over many runs: sweeps (`sweep`, `sweep_grid`) and the paper's tables (`tables`,
`tables_format`). They read run folders through neuv_slam.runs.folder."""

__all__: list[str] = []
