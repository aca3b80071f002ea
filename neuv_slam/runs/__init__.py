"""Runs: a sequence processed into a run folder, and the folder read back.

`folder` (every file name, metrics.json, checkpoints), `runner.run_slam` (either mode),
`sequential`, `multiprocess` + `workers` (the two-process mode), `outputs` (what a run writes),
`monitors` (renders during a run), `evaluate` + `render_eval` + `inputs` (scripts/eval_run.py's
library). Modules are imported one by one (nothing here), so `import neuv_slam.runs` stays cheap.
"""

__all__: list[str] = []
