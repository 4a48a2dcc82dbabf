"""Benchmarks: `python -m arm_idp.bench {gen,planners,replay,labels,train,mapper}` print a table
(JSON with --json); `write_json` is the one way they write it."""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from arm_idp.config import atomic_write_text, os_error_line


def write_json(parser: argparse.ArgumentParser, path: str | os.PathLike, doc: Any) -> int:
    """Writes `doc` as JSON to `path` whole or not at all; returns the exit status.

    A failed write (a full disk, a folder gone read-only) is one line on stderr and status 1: the
    table printed before it is all the run leaves. Check `path` with config.check_output before the
    work.
    """
    try:
        atomic_write_text(json.dumps(doc, indent=2) + "\n", path)
    except OSError as err:
        print(f"{parser.prog}: error: writing {path} failed: {err.strerror or os_error_line(err)}; "
              "the table above is all there is", file=sys.stderr)
        return 1
    return 0
