"""config helpers: dataclass flags and their help, type checks of KEY=VALUE options, writability,
signals as interrupts, default threads, dead writers' temporary files."""
import dataclasses
import errno
import os
import re
import signal
import subprocess
import sys
import tempfile
import time

import pytest

from arm_idp import config


@dataclasses.dataclass(frozen=True)
class _Cfg:
    path: str | None = dataclasses.field(default=None, metadata={"help": "where", "required": True})
    k: int | None = dataclasses.field(default=None,
                                      metadata={"help": "steps (default: the model's)"})
    lr: float = dataclasses.field(default=0.1, metadata={"help": "rate"})
    sizes: tuple[int, ...] = dataclasses.field(default=(1, 2), metadata={"help": "sizes"})
    tags: tuple[str, ...] = dataclasses.field(default=(), metadata={"help": "tags"})


def _help(capsys) -> str:
    parser = config.OneLineParser(prog="p")
    config.add_dataclass_args(parser, _Cfg)
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    return capsys.readouterr().out


def test_help_says_each_default_once_and_never_none(capsys):
    text = " ".join(_help(capsys).split())
    assert "(default: None)" not in text and "(default: ())" not in text
    assert "steps (default: the model's) --lr" in text  # not followed by "(default: None)"
    assert "rate (default: 0.1)" in text and "sizes (default: 1 2)" in text
    assert "usage: p [-h] --path PATH " in text  # a required flag shows without brackets


def test_required_flag_is_one_line_error(capsys):
    parser = config.OneLineParser(prog="p")
    config.add_dataclass_args(parser, _Cfg)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([])
    assert exc.value.code == 2
    assert capsys.readouterr().err == "p: error: the following arguments are required: --path\n"


@pytest.mark.parametrize("values, message", [
    ({"k": "abc"}, r"^--opt: k wants an integer or null, got 'abc'$"),
    ({"lr": "fast"}, r"^--opt: lr wants a number, got 'fast'$"),
    ({"k": True}, r"wants an integer"),
    ({"sizes": 3}, r"sizes wants a list"),
])
def test_check_field_types_names_key_and_type(values, message):
    with pytest.raises(ValueError, match=message):
        config.check_field_types(_Cfg, values, "--opt")


def test_check_field_types_accepts_good_values_and_leaves_unknown_keys():
    config.check_field_types(_Cfg, {"k": 3, "lr": 1, "sizes": [1], "nope": "x", "path": None},
                             "--opt")


def test_check_writable_dir(tmp_path):
    config.check_writable_dir(tmp_path / "a" / "b")  # not there yet: its ancestor is writable
    (tmp_path / "file").write_text("x")
    with pytest.raises(OSError, match="is not a directory"):
        config.check_writable_dir(tmp_path / "file" / "run")
    probe = "/sys"
    try:
        with tempfile.TemporaryFile(dir=probe):
            return  # no read-only directory here to try
    except OSError:
        pass
    with pytest.raises(OSError, match=r"^cannot write in /sys: "):
        config.check_writable_dir("/sys/run")
    assert os.listdir(tmp_path) == ["file"]  # the probe leaves nothing behind


def test_signals_as_interrupt_carries_the_signal():
    with pytest.raises(config.Interrupted) as exc, config.signals_as_interrupt():
        os.kill(os.getpid(), signal.SIGTERM)
    assert exc.value.signum == signal.SIGTERM and exc.value.name == "SIGTERM"
    assert isinstance(exc.value, KeyboardInterrupt)
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the old handler is back


class _SignalsInItsFinaliser:
    """An object whose `__del__` receives SIGTERM: Python prints and swallows the exception the
    handler raises there, as it does for the garbage collector's weakref callbacks (seen in CI)."""

    def __del__(self):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the handler runs here, inside __del__


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_swallowed_signal_still_stops_the_commit_and_the_block(tmp_path):
    out = tmp_path / "x.txt"
    with pytest.raises(config.Interrupted) as exc, config.signals_as_interrupt():
        with config.replace_when_done(out) as tmp:
            tmp.write_text("partial")
            _SignalsInItsFinaliser()  # dropped at once: __del__ runs and its exception is lost
    assert exc.value.signum == signal.SIGTERM
    assert os.listdir(tmp_path) == []  # neither the final name nor the temporary file
    with pytest.raises(config.Interrupted), config.signals_as_interrupt():
        _SignalsInItsFinaliser()  # nothing to commit: the block itself ends with the signal
    with config.signals_as_interrupt():  # the signal is forgotten once its block has ended
        pass


def test_a_deferred_signal_lets_the_writes_land_then_stops(tmp_path):
    """The race of an epoch's end: SIGTERM between the metrics row and the checkpoint left a row
    without its checkpoint, and the run looked unstarted. Inside `interrupts_deferred` both land."""
    rows, ckpt = tmp_path / "metrics.jsonl", tmp_path / "last.pt"
    with pytest.raises(config.Interrupted) as exc, config.signals_as_interrupt():
        with config.interrupts_deferred():
            config.atomic_write_text("row\n", rows)
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)  # the handler runs here and only records the signal
            with config.replace_when_done(ckpt) as tmp:  # its pre-rename check waits too
                tmp.write_text("weights")
            reached_the_end = True
    assert exc.value.signum == signal.SIGTERM and reached_the_end
    assert rows.read_text() == "row\n" and ckpt.read_text() == "weights"
    assert sorted(os.listdir(tmp_path)) == ["last.pt", "metrics.jsonl"]
    with config.signals_as_interrupt(), config.interrupts_deferred():  # nothing pending: no raise
        pass


def _check(path, force=False, flag="--json"):
    config.check_output(config.OneLineParser(prog="p"), path, force, flag=flag)


def test_check_output_refuses_in_one_line_and_creates_the_parent(tmp_path, capsys, monkeypatch):
    (tmp_path / "old.json").write_text("keep")
    (tmp_path / "file").write_text("")
    for path, message in ((tmp_path, r"--json .* is a directory"),
                          (tmp_path / "old.json", r"--json .*old.json exists; pass --force"),
                          (tmp_path / "file" / "x.json", r"--json .*x.json: .*file is not a dir")):
        with pytest.raises(SystemExit) as exc:
            _check(path)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and re.match(rf"p: error: {message}", err), err
    _check(tmp_path / "old.json", force=True)
    _check(tmp_path / "new" / "deeper" / "x.json")
    assert (tmp_path / "new" / "deeper").is_dir() and (tmp_path / "old.json").read_text() == "keep"

    def cannot(self, *a, **k):
        raise OSError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(config.Path, "mkdir", cannot)
    with pytest.raises(SystemExit):
        _check(tmp_path / "other" / "x.json", flag="report")
    assert re.fullmatch(r"p: error: cannot create output folder .*other: Permission denied\n",
                        capsys.readouterr().err)


def test_replace_when_done_renames_on_success_only_with_the_usual_mode(tmp_path):
    target = tmp_path / "sub" / "v.mp4"
    mask = os.umask(0o022)
    try:
        with config.replace_when_done(target) as tmp:
            assert tmp.parent == target.parent and tmp.name.startswith(f".v.{os.getpid()}.")
            assert tmp.name.endswith(".tmp.mp4")  # the suffix kept: ffmpeg picks the format by it
            tmp.write_bytes(b"new")
    finally:
        os.umask(mask)
    assert target.read_bytes() == b"new" and os.listdir(target.parent) == ["v.mp4"]
    assert target.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600
    with pytest.raises(KeyboardInterrupt), config.replace_when_done(target) as tmp:
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt
    assert target.read_bytes() == b"new" and os.listdir(target.parent) == ["v.mp4"]


def test_atomic_write_text_leaves_no_half_file(tmp_path, monkeypatch):
    path = tmp_path / "a.json"
    config.atomic_write_text("one\n", path)
    assert path.read_text() == "one\n"
    real = os.fdopen

    def full(fd, *a, **k):
        real(fd, *a, **k).close()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fdopen", full)
    with pytest.raises(OSError, match="No space left"):
        config.atomic_write_text("two\n", path)
    assert path.read_text() == "one\n" and os.listdir(tmp_path) == ["a.json"]


@pytest.mark.parametrize("cores, threads", [(8, 4), (3, 1), (2, 1), (1, 1)])
def test_default_threads_is_half_the_usable_cores_at_least_one(monkeypatch, cores, threads):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cores)), raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 64)  # the affinity mask wins: it is what is usable
    assert config.default_threads() == threads


def test_default_threads_without_affinity_uses_the_cpu_count(monkeypatch):
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)  # macOS, Windows
    monkeypatch.setattr(os, "cpu_count", lambda: 6)
    assert config.default_threads() == 3
    monkeypatch.setattr(os, "cpu_count", lambda: None)  # unknown
    assert config.default_threads() == 1


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_replace_when_done_removes_dead_writers_temporaries_only(tmp_path):
    """A SIGKILLed writer's `.v.<pid>.<random>.tmp.mp4` goes when v.mp4 is next written; a live
    owner's stays, as do pid-less ones and other final names' (v.json shares the stem)."""
    dead, live = _dead_pid(), os.getpid()
    assert not config.pid_alive(dead) and config.pid_alive(live)
    names = {"dead": f".v.{dead}.abc123.tmp.mp4", "live": f".v.{live}.def456.tmp.mp4",
             "no_pid": ".v.x1y2z3.tmp.mp4", "other_suffix": f".v.{dead}.abc123.tmp.json",
             "other_stem": f".w.{dead}.abc123.tmp.mp4"}
    for name in names.values():
        (tmp_path / name).write_bytes(b"partial")
    with config.replace_when_done(tmp_path / "v.mp4") as tmp:
        tmp.write_bytes(b"new")
    assert set(os.listdir(tmp_path)) == {"v.mp4"} | set(names.values()) - {names["dead"]}
    config.atomic_write_text("{}\n", tmp_path / "v.json")  # the text writer cleans up too
    assert names["other_suffix"] not in os.listdir(tmp_path)
    assert (tmp_path / names["live"]).read_bytes() == b"partial"


def test_remove_dead_temporaries_takes_the_dataset_writers_names(tmp_path):
    dead = _dead_pid()
    for name in (f".d.h5.{dead}.abc123.tmp", f".d.h5.{os.getpid()}.def456.tmp",
                 f".e.h5.{dead}.abc123.tmp"):
        (tmp_path / name).write_bytes(b"partial")
    assert config.remove_dead_temporaries(tmp_path, ".d.h5.", ".tmp") == [
        tmp_path / f".d.h5.{dead}.abc123.tmp"]
    assert len(os.listdir(tmp_path)) == 2
