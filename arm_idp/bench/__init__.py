"""Benchmarks: `python -m arm_idp.bench {gen,planners,stop,replay,labels,train,mapper,limit}` print a
table (JSON with --json); `parse_config` is the command line of those configured by a dataclass, and
`write_json` the one way they all write their JSON."""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Callable, TypeVar

from arm_idp.config import (OneLineParser, add_dataclass_args, atomic_write_text,
                            dataclass_from_args, os_error_line)

T = TypeVar("T")


def parse_config(prog: str, doc: str, cls: type[T], argv: list[str] | None, *,
                 json_help: str = "write the rows as JSON",
                 extra: Callable[[argparse.ArgumentParser], None] | None = None
                 ) -> tuple[T, argparse.ArgumentParser, argparse.Namespace]:
    """One flag per field of `cls` plus --json (and what `extra` adds); a bad value is one line.

    Returns:
        (config, parser, parsed args): the parser for the bench's own one-line checks.
    """
    parser = OneLineParser(prog=prog, description=doc.splitlines()[0], epilog=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_args(parser, cls)
    parser.add_argument("--json", default=None, metavar="PATH", help=json_help)
    if extra is not None:
        extra(parser)
    args = parser.parse_args(argv)
    try:
        cfg = dataclass_from_args(cls, args)
    except (TypeError, ValueError) as err:
        parser.error(str(err))
    return cfg, parser, args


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
