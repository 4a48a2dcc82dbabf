"""Benchmark commands; each prints a table and writes JSON with --json.

    python -m arm_idp.bench gen                # seconds per scene per stage, scenes/s
    python -m arm_idp.bench planners --json b.json
    python -m arm_idp.bench stop               # per-sample vs batch-wise stopping: scenes/s, epoch
    python -m arm_idp.bench replay             # rendering frames/s
    python -m arm_idp.bench labels             # stored labels and images against MuJoCo
    python -m arm_idp.bench train              # two trainings side by side vs one alone
    python -m arm_idp.bench mapper             # mapper forward/backward ms and parameters
    python -m arm_idp.bench limit              # the best mapper IoU the image allows (Bayes limit)
"""
from __future__ import annotations

import importlib
import sys

_COMMANDS = ("gen", "planners", "stop", "replay", "labels", "train", "mapper", "limit")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in _COMMANDS:
        print(f"bench: unknown command {command!r}; choose from {list(_COMMANDS)}", file=sys.stderr)
        return 2
    return importlib.import_module(f"arm_idp.bench.{command}").main(rest)  # each has main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
