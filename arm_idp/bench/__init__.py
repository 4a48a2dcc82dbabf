"""Benchmarks: `python -m arm_idp.bench {gen,planners,replay}` print a table (JSON with --json)."""
