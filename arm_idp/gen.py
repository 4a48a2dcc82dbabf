"""Build the dataset: scenes -> swept C-space, workspace image, expert labels -> one HDF5 file
(the library: arm_idp.datafile.generate; the file: docs/data.md).

    python -m arm_idp.gen                                   # 10000/2000/2000 scenes, bins 18 36
    python -m arm_idp.gen --bins 36 --train 200 --val 50 --test 50 --out data/small.h5
    python -m arm_idp.gen --shard 0/4 --out /tmp/s0.h5      # shard 0 of 4 (0 <= K < N) ...
    python -m arm_idp.gen merge data/arm2dof.h5 /tmp/s0.h5 /tmp/s1.h5 /tmp/s2.h5 /tmp/s3.h5

The arrays depend on the seed and the split sizes only, not on --workers or on sharding.

Safety: nothing appears under --out until the file is complete; an existing file is replaced only
with --force (and only once the new one is complete); a second gen to the same --out while one runs
fails at once. Exit status: 0 done, 2 bad input or an output that cannot be written, 1 a write that
failed during the run (e.g. a full disk: nothing is left behind), 128 + the signal's number when
interrupted (130 Ctrl-C, 143 SIGTERM: no file is left behind either).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import sys
import time
from collections import Counter
from pathlib import Path

from arm_idp import config as config_lib
from arm_idp.datafile.format import SPLITS, DatasetError, error_line
from arm_idp.datafile.generate import (
    DEFAULT_BINS,
    DEFAULT_SIZES,
    SEED_MAX,
    GenConfig,
    SceneRedraw,
    format_summary,
    generate,
)
from arm_idp.world import cspace, expert
from arm_idp.world.scene import IMAGE_SIZE, SceneConfig

_DEFAULT_OUT = "data/arm2dof.h5"
_NAME_MAX = 255  # bytes in a file name on Linux and macOS file systems
# --image-size: below 16 px an obstacle is a few pixels; at 1024 the default splits hold 15 GB
_IMAGE_SIZE_RANGE = (16, 1024)

_bins_type = config_lib.int_type("bins", expert.MIN_BINS)
_size_type = config_lib.int_type("sizes", 0)
_seed_type = config_lib.int_type("seed", 0, SEED_MAX, "2**63-1")
_image_size_type = config_lib.int_type("image size", *_IMAGE_SIZE_RANGE)
_workers_type = config_lib.int_type("workers", 1)


def _shard_type(text: str) -> tuple[int, int]:
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        k, n = -1, 0
    if not 0 <= k < n:
        raise argparse.ArgumentTypeError(f"shard must be K/N with 0 <= K < N, got {text!r}")
    return k, n


def _out_type(text: str) -> Path:
    if not text.strip():
        raise argparse.ArgumentTypeError("the output file name is empty")
    if text.endswith(os.sep):  # Path("d/") is "d": a file named d would be written
        raise argparse.ArgumentTypeError(f"{text!r} names a folder; give a file name, e.g. "
                                         f"{os.path.join(text, 'arm2dof.h5')}")
    return Path(text)


def _check_out(parser: argparse.ArgumentParser, out: Path, force: bool, flag: str) -> None:
    """Fails with one line unless `out` can be written (see config.check_output)."""
    # the writer adds ".", ".<pid>.<random>.tmp" and ".lock" to the name (at most 32 bytes)
    if len(os.fsencode(out.name)) > _NAME_MAX - 32:
        parser.error(f"output file name too long ({len(os.fsencode(out.name))} bytes; at most "
                     f"{_NAME_MAX - 32})")
    config_lib.check_output(parser, out, force, flag=flag)


def _write_failed(prog: str, out: Path, err: OSError) -> int:
    """Reports a write that failed during the run (full disk, I/O error) in one line; returns 1."""
    print(f"{prog}: error: writing {out} failed: {error_line(err)}; no file written",
          file=sys.stderr)
    return 1


def _gen_parser() -> argparse.ArgumentParser:
    parser = config_lib.OneLineParser(prog="python -m arm_idp.gen", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bins", type=_bins_type, nargs="+", default=list(DEFAULT_BINS),
                        help=f"C-space resolutions, each >= {expert.MIN_BINS} (default: 18 36)")
    for split in SPLITS:
        parser.add_argument(f"--{split}", type=_size_type, default=DEFAULT_SIZES[split],
                            help=f"{split} scenes (default: {DEFAULT_SIZES[split]})")
    parser.add_argument("--seed", type=_seed_type, default=0,
                        help="dataset seed, an integer in 0..2**63-1 (default: 0)")
    parser.add_argument("--label", choices=cspace.LABELS, default="swept",
                        help="C-space labels: swept (a cell is occupied if any configuration in "
                             "it collides) or center (only its centre is checked) (default: swept)")
    parser.add_argument("--image-size", type=_image_size_type, default=IMAGE_SIZE,
                        help=f"workspace image side S in pixels, {_IMAGE_SIZE_RANGE[0]}.."
                             f"{_IMAGE_SIZE_RANGE[1]} (default: {IMAGE_SIZE}, the benchmark's; other "
                             "sizes are for studies of what the image's resolution costs: every "
                             "mapper takes its file's size)")
    parser.add_argument("--out", type=_out_type, default=Path(_DEFAULT_OUT),
                        help=f"output file (default: {_DEFAULT_OUT})")
    parser.add_argument("--workers", type=_workers_type, default=None,
                        help=f"worker processes (default: all cores, here {config_lib.usable_cores()})")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing output file (kept until the new one is complete)")
    parser.add_argument("--shard", type=_shard_type, default=None,
                        help="write shard K of N (0 <= K < N) of the same seeded dataset")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    group = parser.add_argument_group("scene distribution (SceneConfig)")
    config_lib.add_dataclass_args(group, SceneConfig)
    return parser


def _merge_main(argv: list[str], command_line: str) -> int:
    from arm_idp.datafile.format import file_attrs, open_checked
    from arm_idp.datafile.merge import merge

    parser = config_lib.OneLineParser(prog="python -m arm_idp.gen merge",
                                     description="Join shards into the file a single run writes.")
    parser.add_argument("out", type=_out_type, help="merged output file")
    parser.add_argument("shards", type=Path, nargs="+", help="shard files (any order)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output file")
    args = parser.parse_args(argv)
    _check_out(parser, args.out, args.force, "output")  # OUT is positional
    t0 = time.perf_counter()
    try:
        with open_checked(args.shards[0], allow_shard=True) as f:
            attrs = file_attrs(f)
        cfg = GenConfig.from_attrs(attrs)
        with config_lib.signals_as_interrupt(), contextlib.closing(SceneRedraw(cfg)) as redraw:
            merge(args.out, args.shards, force=args.force, command_line=command_line,
                  redraw=redraw)
    except (DatasetError, FileExistsError) as err:
        parser.error(str(err))
    except OSError as err:
        return _write_failed(parser.prog, args.out, err)
    except KeyboardInterrupt as err:  # 128 + the signal number (130 Ctrl-C, 143 SIGTERM)
        return config_lib.report_interrupt(err, "no file written")
    print(f"merged {len(args.shards)} shards into {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command_line = shlex.join(["python", "-m", "arm_idp.gen", *argv])
    if argv[:1] == ["merge"]:
        return _merge_main(argv[1:], command_line)
    parser = _gen_parser()
    args = parser.parse_args(argv)
    repeated = sorted(n for n, c in Counter(args.bins).items() if c > 1)
    if repeated:  # "18 18" is more likely a typo for "18 36" than a wish for one resolution
        parser.error(f"--bins lists {', '.join(map(str, repeated))} more than once")
    sizes = {s: getattr(args, s) for s in SPLITS}
    if not any(sizes.values()):
        parser.error("nothing to generate: --train, --val and --test are all 0")
    try:
        scene_cfg = config_lib.dataclass_from_args(SceneConfig, args)
        cfg = GenConfig(bins=tuple(sorted(args.bins)), seed=args.seed, label=args.label,
                        image_size=args.image_size, scene=scene_cfg)
    except (TypeError, ValueError) as err:
        parser.error(str(err))
    _check_out(parser, args.out, args.force, "--out")
    workers = args.workers or config_lib.usable_cores()
    try:
        with config_lib.signals_as_interrupt():
            stats = generate(cfg, sizes, args.out, workers=workers, shard=args.shard, force=args.force,
                             command_line=command_line, progress=not args.no_progress)
    except (DatasetError, FileExistsError) as err:  # another gen on --out; or it finished first
        parser.error(str(err))
    except OSError as err:
        return _write_failed(parser.prog, args.out, err)
    except KeyboardInterrupt as err:  # 128 + the signal number (130 Ctrl-C, 143 SIGTERM)
        return config_lib.report_interrupt(err, "no file written")
    print(format_summary(stats, args.out, cfg))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
