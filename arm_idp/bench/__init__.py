"""Benchmarks: `python -m arm_idp.bench {gen,planners,stop,replay,labels,train,mapper,limit}`
print a table (JSON with --json); below, what several of them share."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Callable, TypeVar

from arm_idp.config import (OneLineParser, add_dataclass_args, atomic_write_text, check_output,
                            dataclass_from_args, os_error_line, resolve_device)

T = TypeVar("T")


def parse_config(prog: str, doc: str, cls: type[T], argv: list[str] | None, *,
                 check: Callable[[T, argparse.ArgumentParser], None] | None = None,
                 json_help: str = "write the rows as JSON",
                 extra: Callable[[argparse.ArgumentParser], None] | None = None
                 ) -> tuple[T, argparse.ArgumentParser, argparse.Namespace]:
    """One flag per field of `cls` plus --json (and what `extra` adds); a bad value is one line,
    before the work: `check(cfg, parser)`'s own refusals, then a `device` field and --json."""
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
    if check is not None:
        check(cfg, parser)
    if hasattr(cfg, "device"):
        try:
            resolve_device(cfg.device)
        except ValueError as err:
            parser.error(str(err))
    if args.json:
        check_output(parser, args.json, force=True, flag="--json")
    return cfg, parser, args


def write_json(parser: argparse.ArgumentParser, path: str | os.PathLike | None, doc: Any) -> int:
    """Writes `doc` as JSON to `path` (none: nowhere) whole or not at all; returns the exit status
    (a failed write: one line and 1, so check `path` with config.check_output before the work)."""
    if not path:
        return 0
    try:
        atomic_write_text(json.dumps(doc, indent=2) + "\n", path)
    except OSError as err:
        print(f"{parser.prog}: error: writing {path} failed: {err.strerror or os_error_line(err)}; "
              "the table above is all there is", file=sys.stderr)
        return 1
    return 0


def sync(device: Any) -> None:
    """Waits for a CUDA device's queued work, so that a clock reading covers it."""
    if device.type == "cuda":
        import torch  # local: the torch-free benches import this package too

        torch.cuda.synchronize(device)


def timed_step(module: Any, forward: Callable[[], tuple[Any, T]], device: Any
               ) -> tuple[tuple[float, float, float, float], T]:
    """One step of `forward() -> (loss, extra)`: ((fwd, bwd wall s, fwd, bwd CPU s), extra)."""
    module.zero_grad(set_to_none=True)
    sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    loss, extra = forward()
    sync(device)
    t1, c1 = time.perf_counter(), time.process_time()
    loss.backward()
    sync(device)
    t2, c2 = time.perf_counter(), time.process_time()
    return (t1 - t0, t2 - t1, c1 - c0, c2 - c1), extra
