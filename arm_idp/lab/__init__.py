"""The lab: grids and recipes of `train` runs (grid, recipes), where each run stands (state),
running them (scheduler), their tables and figures (report), and publishing and re-checking
results (publish, verify, tables). Behind `python -m arm_idp.experiments`."""
