"""TrainConfig on the command line: train's flags (one per field; the settings of `TRAIN_OPTS`
through one `--train-opt KEY=VALUE`), the config a command line means, and the flags in which a
saved run's config and a new one differ (a resume, a grid's or a recipe's run)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from arm_idp.config import add_dataclass_args, check_field_types, dataclass_from_args
from arm_idp.learn.config import TRAIN_OPTS, TrainConfig, flag, parse_opts, runs_config_from
from arm_idp.learn.resolve import ConfigError
from arm_idp.runs import CONFIG_FILE

# fields that may differ on --resume: how long, where and how fast, not what is trained
RESUME_MAY_CHANGE = ("epochs", "workers", "device", "figure_scenes", "threads")
# fields that mean nothing to a C-space run (no mapper)
_WORKSPACE_ONLY = ("mapper_opt", "mapper_epochs", "planner_epochs", "joint_lr", "sdf_weight")


def add_train_args(parser: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field, and --train-opt for the fields of TRAIN_OPTS."""
    add_dataclass_args(parser, TrainConfig, skip=TRAIN_OPTS)
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    parser.add_argument(
        "--train-opt", nargs="+", action="extend", metavar="KEY=VALUE",
        help="settings without a flag of their own, JSON values (default: "
        + ", ".join(f"{k}={defaults[k]}" for k in TRAIN_OPTS)
        + "; docs/cli.md says what each does)",
    )


def given_fields(args: argparse.Namespace) -> list[str]:
    """The TrainConfig fields a command line sets (its flags and --train-opt keys)."""
    opts = parse_opts(tuple(args.train_opt or ()), "--train-opt")
    return [f.name for f in dataclasses.fields(TrainConfig)
            if getattr(args, f.name, None) is not None or f.name in opts]


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed flags (unset ones keep the defaults); a bad --train-opt key or
    value, or one TrainConfig refuses, raises a one-line ValueError naming the flag."""
    opts = parse_opts(tuple(args.train_opt or ()), "--train-opt")
    unknown = sorted(set(opts) - set(TRAIN_OPTS))
    if unknown:
        raise ValueError(f"--train-opt: unknown key(s) {', '.join(unknown)}; choose from "
                         f"{', '.join(TRAIN_OPTS)}")
    check_field_types(TrainConfig, opts, "--train-opt")
    floats = {f.name for f in dataclasses.fields(TrainConfig) if "float" in str(f.type)}
    opts = {k: float(v) if k in floats and type(v) is int else v for k, v in opts.items()}
    return dataclass_from_args(TrainConfig, args, **opts)


def config_from_argv(argv: list[str]) -> TrainConfig:
    """The TrainConfig that train would read from `argv`; a bad flag raises ValueError."""

    class Parser(argparse.ArgumentParser):
        def error(self, message: str) -> None:  # type: ignore[override]
            raise ValueError(message)

    parser = Parser(add_help=False)
    add_train_args(parser)
    try:
        return config_from_args(parser.parse_args(argv))
    except TypeError as e:
        raise ValueError(str(e)) from None


def _same(key: str, old: Any, new: Any) -> bool:
    if key in ("data", "init_planner", "init_mapper") and old is not None and new is not None:
        return Path(old).resolve() == Path(new).resolve()  # one file, however it is spelled
    return old == new


def _meant(cfg: TrainConfig, key: str) -> Any:
    """What a field means for the run: a default that depends on the planner resolved
    (--jac-weight, --schedule), options as a dict (their order means nothing), a workspace
    field of a C-space run unused (None)."""
    if key == "jac_weight":
        return cfg.penalty
    if key == "schedule":
        return cfg.planner_schedule
    if key in _WORKSPACE_ONLY and cfg.mapper is None and cfg.init_mapper is None:
        return None
    if key in ("planner_opt", "mapper_opt"):
        return parse_opts(getattr(cfg, key), flag(key))
    return getattr(cfg, key)


def changed_flags(saved: TrainConfig, cfg: TrainConfig, names: list[str] | None = None
                  ) -> list[str]:
    """"--FLAG OLD -> NEW" for each field of `names` (default: all) in which `cfg` differs from
    the `saved` run's config, but those a resume may change."""
    names = [f.name for f in dataclasses.fields(TrainConfig)] if names is None else names

    def shown(c: TrainConfig, k: str) -> str:
        value = getattr(c, k) if k.endswith("_opt") else _meant(c, k)
        return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)

    derived = {"k"} if cfg.k is None and cfg.init_planner is not None else set()
    return [  # a K left to --init-planner is saved as the K train scaled for it
        f"{flag(k)} {shown(saved, k)} -> {shown(cfg, k)}"
        for k in names
        if k not in (*RESUME_MAY_CHANGE, "out", *derived)
        and not _same(k, _meant(saved, k), _meant(cfg, k))
    ]


def resumed_config(cfg: TrainConfig, given: list[str]) -> TrainConfig:
    """The config saved in cfg.out, with the RESUME_MAY_CHANGE fields the command line gave
    (`given`) taken from `cfg`; ConfigError when any other differs."""
    if cfg.out is None:
        raise ConfigError("--resume needs --out RUN_DIR")
    saved_path = Path(cfg.out) / CONFIG_FILE
    if not (Path(cfg.out) / "last.pt").is_file() or not saved_path.is_file():
        raise ConfigError(f"--resume: {cfg.out} holds no last.pt / config.json to resume from")
    try:
        saved = runs_config_from(json.loads(saved_path.read_text()))
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"--resume: cannot read {saved_path}: {e}") from None
    differ = changed_flags(saved, cfg, given)
    if differ:
        raise ConfigError(
            f"--resume: {', '.join(differ)} differ from the run in {cfg.out}; a resume may only "
            f"change {', '.join(flag(k) for k in RESUME_MAY_CHANGE)} and --no-progress "
            "(start a new run with another --out to train something else)")
    kept = {k: getattr(cfg, k) for k in RESUME_MAY_CHANGE if k in given}
    kept.setdefault("threads", None)  # a thread count belongs to the machine, not to the run
    try:
        return dataclasses.replace(saved, **kept, out=cfg.out)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"--resume: {e}") from None
