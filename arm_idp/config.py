"""Shared helpers: config <-> JSON, dataclass -> argparse flags, device choice, safe file writes."""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import types
import typing
from collections.abc import Iterator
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
    """Builds `cls` from a dict, lists as tuples where the field is a tuple; an unknown key
    raises TypeError, so a stale or foreign config cannot be loaded silently."""
    tuples = {key for key, hint in typing.get_type_hints(cls).items()
              if hint is tuple or typing.get_origin(hint) is tuple}
    return cls(**{key: tuple(value) if isinstance(value, list) and key in tuples else value
                  for key, value in d.items()})


def add_dataclass_args(parser: argparse.ArgumentParser, cls: type, *,
                       skip: tuple[str, ...] = ()) -> None:
    """Adds one kebab-case flag per field of `cls` (scalars and tuples), each defaulting to None
    so that `dataclass_from_args` keeps an unset flag's dataclass default. Field metadata: "help"
    (with "(default: X)" unless it says the default, or that is None or empty), "required",
    "extend" (a list flag given twice adds up), "metavar"."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.init:
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        help_text = f.metadata.get("help", "")
        if "default" not in help_text and default not in (None, ()):
            shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
            help_text = f"{help_text} (default: {shown})".strip()
        kind, nargs = _argparse_type(hints[f.name])
        extend = {"action": "extend"} if f.metadata.get("extend") else {}
        parser.add_argument("--" + f.name.replace("_", "-"), type=kind, nargs=nargs, default=None,
                            help=help_text, required=bool(f.metadata.get("required", False)),
                            metavar=f.metadata.get("metavar"), **extend)


def check_field_types(cls: type, values: dict[str, Any], flag: str) -> None:
    """Raises ValueError naming the key and the type it wants when a KEY=VALUE option's value
    has the wrong type (else `hidden=abc` fails later inside a comparison). Unknown keys are
    left to the constructor, which lists the valid ones; an int is a valid float."""
    hints = typing.get_type_hints(cls)
    for key, value in values.items():
        if key not in hints:
            continue
        wanted = _value_types(hints[key])
        if not any(_is_instance(value, t) for t in wanted):
            names = " or ".join(_TYPE_NAMES.get(t, getattr(t, "__name__", str(t))) for t in wanted)
            raise ValueError(f"{flag}: {key} wants {names}, got {value!r}")


_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false",
               type(None): "null", tuple: "a list"}


def _value_types(hint: Any) -> list[Any]:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return [t for a in typing.get_args(hint) for t in _value_types(a)]
    if origin is tuple or hint is tuple:
        return [tuple]
    return [hint]


def _is_instance(value: Any, kind: Any) -> bool:
    if kind in (int, float) and isinstance(value, bool):  # JSON true is no number
        return False
    kinds = {float: (int, float), tuple: (list, tuple)}.get(kind, kind)
    return isinstance(value, kinds) if isinstance(kind, type) else True


def check_writable_dir(path: str | os.PathLike) -> None:
    """Raises OSError (one line) unless files can be created in `path` or, when it does not
    exist yet, its nearest existing ancestor. A real probe file is created: `os.access` says
    yes to root on a read-only mount."""
    target = Path(path).absolute()
    probe = target
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise OSError(f"{target}: {probe} is not a directory")
    try:
        tempfile.TemporaryFile(dir=probe).close()
    except OSError as e:
        raise OSError(f"cannot write in {probe}: {e.strerror or e}") from None


def check_output(parser: argparse.ArgumentParser, path: str | os.PathLike, force: bool, *,
                 flag: str = "--out") -> None:
    """Fails with one line (`parser.error`, status 2) unless `path` can be written: refuses a
    folder, an existing file without `force` and an unwritable parent; creates a missing parent.
    `flag` names the path in the message ("--out", "--json", "output")."""
    path = Path(path)
    if path.is_dir():
        parser.error(f"{flag} {path} is a directory")
    if path.exists() and not force:
        parser.error(f"{flag} {path} exists; pass --force to overwrite it")
    try:
        check_writable_dir(path.parent)
    except OSError as err:
        parser.error(f"{flag} {path}: {err}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        parser.error(f"cannot create output folder {path.parent}: {err.strerror or err}")


def file_mode() -> int:
    """The mode of a new file here: rw for all the umask allows (mkstemp's files are 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask  # what open() asks for a new file; the umask takes bits off


@contextlib.contextmanager
def replace_when_done(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary name beside `path` that becomes `path` only when the block succeeds:
    `.STEM.<pid>.<random>.tmp.SUFFIX`, with the suffix (ffmpeg and matplotlib choose the format by
    it) and the usual mode, removed on every exit path but SIGKILL; what a SIGKILLed writer of the
    same `path` left is removed here (`remove_dead_temporaries`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temporaries(path.parent, f".{path.stem}.", f".tmp{path.suffix}")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.{os.getpid()}.", suffix=f".tmp{path.suffix}",
                               dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, file_mode())
        yield Path(tmp)
        raise_if_interrupted()  # a signal whose exception was swallowed must not commit the file
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists (another user's live process counts as alive)."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):  # overflow: no such pid can exist
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def remove_dead_temporaries(folder: str | os.PathLike, prefix: str, suffix: str) -> list[Path]:
    """Removes and returns the files `PREFIX<pid>.<random>SUFFIX` in `folder` whose owner pid is
    dead (a SIGKILLed writer cannot remove its own); a live writer's file is never touched."""
    pattern = re.compile(rf"{re.escape(prefix)}(\d+)\.[^.]+{re.escape(suffix)}")
    removed = []
    for entry in Path(folder).iterdir():
        match = pattern.fullmatch(entry.name)
        if match and not pid_alive(int(match.group(1))):
            with contextlib.suppress(FileNotFoundError):  # another writer removed it first
                entry.unlink()
                removed.append(entry)
    return removed


def atomic_write_text(text: str, path: str | os.PathLike) -> None:
    """Writes `text` to `path` whole or not at all (through `replace_when_done`)."""
    with replace_when_done(path) as tmp:
        # no O_CREAT: the file written is the one mkstemp made, with its mode
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_TRUNC), "w") as f:
            f.write(text)


def os_error_line(e: OSError) -> str:
    """One line for a failed write or read: the strerror and the file, without errno noise."""
    if e.strerror:
        return f"{e.filename}: {e.strerror}" if e.filename is not None else e.strerror
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def _argparse_type(hint: Any) -> tuple[Any, Any]:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return _argparse_type(next(a for a in typing.get_args(hint) if a is not type(None)))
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
    given = {f.name: getattr(args, f.name, None) for f in dataclasses.fields(cls)}
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items() if v is not None}
    return cls(**{**kwargs, **overrides})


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


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; else what `platform` knows)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown"


def environment() -> dict:
    """What a run's numbers may depend on beyond its flags: Python, the platform, the CPU and
    the version of every installed distribution."""
    import importlib.metadata

    packages = {d.metadata["Name"].lower(): d.version for d in importlib.metadata.distributions()
                if d.metadata["Name"]}
    return {"python": platform.python_version(), "platform": platform.platform(),
            "cpu": cpu_model(), "cpu_count": os.cpu_count(),
            "packages": dict(sorted(packages.items()))}


def show_progress(progress: bool = True) -> bool:
    """Progress bars only on a terminal: in a job log a bar's redraws are thousands of lines."""
    return progress and sys.stderr.isatty()


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return cores or 1


def default_threads() -> int:
    """Intra-op threads per process by default: half the usable cores (at least 1), so two runs
    side by side do not fight over them (two threads each on 2 cores: steps 3.5x-36x slower)."""
    return max(1, usable_cores() // 2)


def int_type(what: str, low: int, high: int | None = None, high_text: str = "") -> Any:
    """An argparse type: an integer >= low (and <= high), else "WHAT must be an integer ...,
    got 'TEXT'" as the flag's one-line error."""
    bounds = f">= {low}" if high is None else f"in {low}..{high_text or high}"

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = None
        if n is None or n < low or (high is not None and n > high):
            raise argparse.ArgumentTypeError(f"{what} must be an integer {bounds}, got {text!r}")
        return n

    return parse


def require_at_least(parser: argparse.ArgumentParser, **minimums: tuple[Any, int]) -> None:
    """Fails with "--NAME must be >= LOW, got VALUE" for the first NAME=(value, low) whose value
    (when given, not None) is below low."""
    for name, (value, low) in minimums.items():
        if value is not None and value < low:
            parser.error(f"--{name.replace('_', '-')} must be >= {low}, got {value}")


def set_threads(threads: int) -> None:
    """Sets torch's intra-op thread count, >= 1 as every CLI checks (imports torch: call it from
    learning-side CLIs only)."""
    import torch

    torch.set_num_threads(threads)


def resolve_device(name: str) -> "Any":
    """'auto' | 'cpu' | 'cuda' (or 'cuda:K') as a torch.device; 'auto' picks CUDA when present."""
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


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM as an exception; `signum` says which (exit status 128 + signum)."""

    def __init__(self, signum: int = 2):
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def report_interrupt(err: KeyboardInterrupt, what: str, prog: str = "") -> int:
    """Prints one line, "PROGinterrupted (SIGNAME): WHAT", for Ctrl-C or a SIGTERM that stopped
    the work; returns the exit status 128 + the signal number (130 Ctrl-C, 143 SIGTERM)."""
    signum = getattr(err, "signum", signal.SIGINT)  # a plain Ctrl-C KeyboardInterrupt has none
    print(f"{prog}interrupted ({signal.Signals(signum).name}): {what}", file=sys.stderr)
    return 128 + signum


# signals received inside `signals_as_interrupt`, newest last; see `raise_if_interrupted`
_received_signals: list[int] = []
_deferring: list[bool] = []  # one entry per open `interrupts_deferred` block


def raise_if_interrupted() -> None:
    """Raises `Interrupted` again if a signal arrived inside `signals_as_interrupt`: a handler's
    exception raised inside a weakref callback or `__del__` is swallowed, and the work would go
    on to write its file. Loops call it per item, every commit of a file before its rename."""
    if _received_signals and not _deferring:
        raise Interrupted(_received_signals[-1])


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Holds a SIGTERM or Ctrl-C that arrives inside the block until it ends, then raises it as
    `Interrupted`: for writes that land together or not at all (an epoch's metrics row and its
    checkpoints). Inside `signals_as_interrupt` only; the block should be short."""
    _deferring.append(True)
    try:
        yield
    finally:
        _deferring.pop()
    raise_if_interrupted()


@contextlib.contextmanager
def signals_as_interrupt() -> Iterator[None]:
    """Turns SIGTERM and Ctrl-C into `Interrupted` (a KeyboardInterrupt), so that `finally`
    blocks run and the CLI can say where it stopped. A swallowed one is raised at the next
    check, at the latest when the block ends. Outside the main thread signals are left alone.
    """

    def handler(signum, frame):
        _received_signals.append(signum)
        if not _deferring:
            raise Interrupted(signum)

    try:
        previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    except ValueError:  # not the main thread
        yield
        return
    depth = len(_received_signals)
    try:
        yield
        raise_if_interrupted()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        del _received_signals[depth:]
