"""Shared dataclass helpers: config <-> JSON, dataclass -> argparse flags, device choice."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

REPO_ROOT = Path(__file__).resolve().parent.parent


def to_dict(cfg: Any) -> dict[str, Any]:
    """Returns a JSON-ready dict of a (possibly nested) dataclass; tuples become lists."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def to_json(cfg: Any) -> str:
    return json.dumps(dataclasses.asdict(cfg), sort_keys=True)


def from_dict(cls: type[T], d: dict[str, Any]) -> T:
    """Builds `cls` from a dict; lists become tuples where the field is a tuple.

    An unknown key raises TypeError (the dataclass constructor does it), so a stale or
    foreign config cannot be loaded silently.
    """
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in d.items():
        hint = hints.get(key)
        if isinstance(value, list) and _is_tuple_hint(hint):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


def _is_tuple_hint(hint: Any) -> bool:
    return hint is tuple or typing.get_origin(hint) is tuple


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type, *, skip: tuple[str, ...] = ()) -> None:
    """Adds one kebab-case flag per field of `cls` (scalars and fixed-length tuples).

    Defaults and `field(metadata={"help": ...})` show in --help; every flag defaults to
    None so `dataclass_from_args` keeps the dataclass default when a flag is not given.
    """
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        hint = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else None
        help_text = f"{f.metadata.get('help', '')} (default: {default})"
        kind, nargs = _argparse_type(hint)
        parser.add_argument(_flag(f.name), type=kind, nargs=nargs, default=None, help=help_text)


def _argparse_type(hint: Any) -> tuple[Any, Any]:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return _argparse_type(args[0])
    if origin is tuple:
        args = typing.get_args(hint)
        return args[0], len(args) if Ellipsis not in args else "+"
    if hint is bool:
        return _parse_bool, None
    return hint, None


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {text!r}")


def dataclass_from_args(cls: type[T], args: argparse.Namespace, **overrides: Any) -> T:
    """Builds `cls` from the flags `add_dataclass_args` made; unset flags keep defaults."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        value = getattr(args, f.name, None)
        if value is not None:
            kwargs[f.name] = tuple(value) if isinstance(value, list) else value
    kwargs.update(overrides)
    return cls(**kwargs)


def git_commit() -> str:
    """Returns the repository's HEAD commit (with '+dirty' when modified), or 'unknown'."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                                text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=REPO_ROOT, capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (commit + ("+dirty" if dirty.strip() else "")) if commit else "unknown"


def default_threads() -> int:
    """Intra-op threads per process by default: half the usable cores (at least 1), so two runs
    side by side do not fight over the cores (on 2 shared cores two threads each made a training
    step 3.5x-36x slower)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, (cores or 1) // 2)


def set_threads(threads: int) -> None:
    """Sets torch's intra-op thread count (imports torch: call it from learning-side CLIs only)."""
    import torch

    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)


def resolve_device(name: str) -> "Any":
    """Maps 'auto' | 'cpu' | 'cuda' (or 'cuda:K') to a torch.device; 'auto' picks CUDA when present."""
    import torch  # local: config is imported by torch-free stages (scene, cspace, expert)

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but CUDA is not available")
    if name != "cpu" and not name.startswith("cuda"):
        raise ValueError(f"unknown device {name!r}; choose from ['auto', 'cpu', 'cuda']")
    return torch.device(name)


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports bad input in exactly one line (no usage block), exit status 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")
