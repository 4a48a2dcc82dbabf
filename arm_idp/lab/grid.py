"""Grid and recipe files → runs: a grid TOML expands into ordinary `train` runs (`load_grid`), a
recipe into its stages (`lab.recipes`), each a `RunSpec` (its name, train command and checked
`TrainConfig`) in a `Grid`. The file format, run names and cells: docs/experiments.md."""

from __future__ import annotations

import dataclasses
import difflib
import functools
import itertools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from arm_idp.world.expert import MIN_BINS

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

PROG = "python -m arm_idp.experiments"
RUNS_FOLDER = "runs"  # a published experiment's best runs: TO/runs/NAME
RECIPE_TABLE = "recipe.toml"  # the recipe of a published recipe experiment
_TOP_KEYS = ("out", "planners", "k", "seeds", "labels", "average_k", "data", "train", "bins",
             "task", "family", "planner", "evaluate")
_RESERVED = ("data", "bins", "planner", "k", "seed", "out", "threads")  # set by the grid itself
_OPT_KEYS = ("planner_opt", "mapper_opt")  # KEY=VALUE lists, written as TOML tables
DEFAULT_LABEL = "swept"  # the one label mode a run name does not spell out


def task_name(task: str, bins: int, label: str) -> str:
    return f"{task}-{bins}" + ("" if label == DEFAULT_LABEL else f"-{label}")


class GridError(ValueError):
    """A grid file that cannot be run as written (one-line message)."""


@dataclass(frozen=True)
class RunSpec:
    """One grid point: a `train` run and its coordinates."""

    name: str
    task: str
    bins: int
    label: str
    planner: str
    k: int
    seed: int
    argv: tuple[str, ...]  # train's flags, --out included
    out: Path
    data: str
    total_epochs: int
    config: Any = field(default=None, compare=False)  # the TrainConfig train will see
    after: tuple[str, ...] = ()  # a recipe's: the runs (names) this one starts from

    @property
    def family(self) -> str:
        return self.planner.removeprefix("id-")

    @property
    def form(self) -> str:
        return "IDP" if self.planner.startswith("id-") else "ADP"

    @property
    def has_mapper(self) -> bool:
        return "--mapper" in self.argv


@dataclass(frozen=True)
class Grid:
    path: Path
    text: str
    out: Path
    runs: tuple[RunSpec, ...]
    average_k: bool
    executed: int
    dynamic: bool
    k_scale: tuple[int, ...] = ()  # test-time K sweep of each cell's best run, x its K
    eval_bins: tuple[int, ...] = ()  # other resolutions its best C-space runs also plan
    eval_data: str | None = None  # the file of those resolutions (default: each run's own)
    mapper_from: tuple[tuple[int, str], ...] = ()  # (bins, workspace run): its mapper, C-space
    # runs at those bins planning behind it (evaluate --mapper-from)
    kind: str = "grid"  # or "recipe" (`recipes.load_recipe`)
    final: tuple[str, ...] = ()  # a recipe's: the runs evaluated ([evaluate] stages, each seed)
    records: dict = field(default_factory=dict, compare=False)  # a recipe's, by run name

    def cell(self, spec: RunSpec) -> tuple:
        """The table row a run belongs to (K too unless the grid averages over K)."""
        key = (spec.task, spec.bins, spec.label, spec.planner)
        return key if self.average_k else (*key, spec.k)

    def evaluated(self, pending: set[str] = frozenset()) -> list[RunSpec]:
        """The runs [evaluate] evaluates: a recipe's last stages with a result or `pending` (to be
        trained first), a grid's best run of each cell once all the cell's runs are done."""
        from arm_idp.lab.state import DONE, best_of_cell, run_state

        if self.kind == "recipe":
            return [s for s in self.runs if s.name in self.final
                    and (s.name in pending or run_state(s) in DONE)]
        cells: dict[tuple, list[RunSpec]] = {}
        for spec in self.runs:
            cells.setdefault(self.cell(spec), []).append(spec)
        return [b for b in map(best_of_cell, cells.values()) if b is not None]


def _table(doc: dict, key: str, where: str) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise GridError(f"{where}: {key} must be a table")
    return value


def _list(doc: dict, key: str, kind: type, where: str, default: list | None = None) -> list:
    value = doc.get(key, default)
    if not isinstance(value, list) or not value or not all(
            isinstance(v, kind) and not isinstance(v, bool) for v in value) \
            or len(set(value)) != len(value):
        raise GridError(f"{where}: {key} must be a non-empty list of distinct {kind.__name__}s, "
                        f"got {value!r}")
    return value


@functools.lru_cache(maxsize=1)
def _keys() -> tuple[tuple[str, ...], frozenset[str]]:
    """TrainConfig's field names, and the planners' config keys that are not one of them."""
    from arm_idp.learn import TrainConfig
    from arm_idp.nets.planners import PLANNERS, config_keys

    fields = tuple(f.name for f in dataclasses.fields(TrainConfig))
    return fields, frozenset(k for p in PLANNERS for k in config_keys(p)) - set(fields)


def _flags(table: dict, where: str, skip: tuple[str, ...] = (),
           reserved: tuple[str, ...] = _RESERVED) -> dict:
    """A table of train settings: TrainConfig's field names (planner_opt / mapper_opt as
    tables), and any planner config key (hidden = 32), which joins planner_opt."""
    fields, planner_keys = _keys()
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = key.replace("-", "_")
        if name in skip:
            continue
        if name in reserved:
            raise GridError(f"{where}: {key} is set by the grid itself (planners, k, seeds, "
                            "[data], [task.NAME] bins), not in a flag table")
        if name in planner_keys:
            name, value = "planner_opt", {name: value}
        elif name not in fields:
            hint = difflib.get_close_matches(name, [*fields, *planner_keys], n=1)
            raise GridError(f"{where}: unknown train flag {key!r}"
                            + (f" (did you mean {hint[0]!r}?)" if hint else ""))
        if name in _OPT_KEYS and not isinstance(value, dict):
            raise GridError(f"{where}: {key} must be a table, e.g. {key} = {{ contract = false }}")
        out[name] = {**out.get(name, {}), **value} if name in _OPT_KEYS else value
    return out


def _argv(*tables: dict) -> list[str]:
    """Train's command line from tables of settings, later tables winning (options merged key
    by key); the settings without a flag of their own go through --train-opt."""
    from arm_idp.learn import TRAIN_OPTS, format_opts

    merged: dict[str, Any] = {}
    for table in tables:
        for key, value in table.items():
            if key in TRAIN_OPTS:
                key, value = "train_opt", {key: value}
            merged[key] = {**merged.get(key, {}), **value} if key in (*_OPT_KEYS, "train_opt") \
                else value
    argv = []
    for key, value in merged.items():
        values = (format_opts(value) if isinstance(value, dict)
                  else value if isinstance(value, list) else [value])
        if values:
            argv += ["--" + key.replace("_", "-"), *map(str, values)]
    return argv


_EVALUATE_KEYS = ("executed", "dynamic", "k_scale", "bins", "data", "mapper_from")


def _evaluate_table(ev: dict, where: str, extra: tuple[str, ...] = ()) -> dict[str, Any]:
    """Grid's evaluation fields of an [evaluate] table; `extra`: keys a recipe reads itself."""
    executed, dynamic = ev.get("executed", 0), ev.get("dynamic", False)
    if set(ev) - {*_EVALUATE_KEYS, *extra} or type(executed) is not int \
            or executed < 0 or not isinstance(dynamic, bool):
        raise GridError(f"{where}: [evaluate] takes executed = N >= 0, dynamic = true/false, "
                        "k_scale = [1, 2, 4], bins = [36, 72], data = \"FILE.h5\" (of those "
                        "bins), mapper_from = { 18 = \"RUN\" }"
                        + "".join(f", {key} = [...]" for key in extra))
    k_scale, eval_bins = ([] if key not in ev else _list(ev, key, int, f"{where} [evaluate]")
                          for key in ("k_scale", "bins"))
    for key, values, low in (("k_scale", k_scale, 1), ("bins", eval_bins, MIN_BINS)):
        if any(v < low for v in values):
            raise GridError(f"{where}: [evaluate] {key} must be integers >= {low}, got {values}")
    if eval_bins and not k_scale:
        k_scale = [1]  # each other resolution at its scaled K
    eval_data = ev.get("data")
    if eval_data is not None and (not isinstance(eval_data, str) or not eval_bins):
        raise GridError(f"{where}: [evaluate] data = \"FILE.h5\" names the file of [evaluate] "
                        f"bins (and needs them), got {eval_data!r}")
    mapper_from = ev.get("mapper_from", {})
    if not isinstance(mapper_from, dict) or not all(
            k.isdigit() and isinstance(v, str) for k, v in mapper_from.items()):
        raise GridError(f"{where}: [evaluate] mapper_from maps bins to a workspace run, e.g. "
                        f"{{ 18 = \"results/workspace/i17-ws18-kin\" }}, got {mapper_from!r}")
    return {"executed": executed, "dynamic": dynamic, "k_scale": tuple(k_scale),
            "eval_bins": tuple(eval_bins), "eval_data": eval_data,
            "mapper_from": tuple(sorted((int(k), v) for k, v in mapper_from.items()))}


def run_config(argv: list[str], data: str, attrs: dict[str, dict], where: str) -> Any:
    """The TrainConfig train reads from `argv`, resolved before its files exist so that a refused
    option fails before any training (`attrs`: each data file's image attributes, read once)."""
    from arm_idp.learn import ConfigError, config_from_argv, resolve

    try:
        cfg = config_from_argv(argv)
        if cfg.mapper and data not in attrs:  # a C-space run reads no image attributes
            attrs[data] = _image_attrs(data)
        resolve(cfg, files=False, attrs=attrs[data] if cfg.mapper else None)
    except ConfigError as e:  # resolve's: a grid's tables, not train's flags
        msg = str(e).removeprefix("bad planner config: ")
        msg = msg.replace("--mapper-opt: ", f"mapper_opt of the {cfg.mapper} mapper: ", 1)
        raise GridError(f"{where}: {msg}") from None
    except (TypeError, ValueError) as e:
        raise GridError(f"{where}: {e}") from None
    return cfg


def read_toml(path: Path, kind: str, keys: tuple[str, ...]) -> tuple[str, dict]:
    """(text, table) of a grid or recipe file (`kind`) holding only `keys` (else a GridError)."""
    try:
        text = path.read_text()
        doc = tomllib.loads(text)
    except OSError as e:
        raise GridError(f"cannot read {kind} {path}: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise GridError(f"{path}: not valid TOML: {e}") from None
    unknown = sorted(set(doc) - set(keys))
    if unknown:
        raise GridError(f"{path}: unknown key(s) {unknown}; a {kind} holds {list(keys)}")
    return text, doc


def load_grid(path: str | os.PathLike, out: str | None = None, seeds: list[int] | None = None
              ) -> Grid:
    """Expands a grid file, each run's flags checked as `train` checks them (else a GridError)."""
    from arm_idp.nets.planners import PLANNERS

    path, where = Path(path), str(path)
    text, doc = read_toml(path, "grid", _TOP_KEYS)
    planners = _list(doc, "planners", str, where)
    bad = [p for p in planners if p not in PLANNERS]
    if bad:
        raise GridError(f"{where}: unknown planner {bad[0]!r}; choose from {sorted(PLANNERS)}")
    ks, seeds = _list(doc, "k", int, where), seeds or _list(doc, "seeds", int, where)
    labels, data = _list(doc, "labels", str, where, [DEFAULT_LABEL]), _table(doc, "data", where)
    for label in labels:
        if not isinstance(data.get(label), str):
            raise GridError(f"{where}: [data] needs {label} = \"FILE.h5\", the dataset of label "
                            f"{label!r}")

    def tables(key: str, names: Any = None, skip: tuple[str, ...] = ()) -> dict[str, dict]:
        found = _table(doc, key, where)
        for name, table in found.items():
            if names is not None and name not in names:  # a typo would silently drop its flags
                raise GridError(f"{where}: [{key}.{name}] names no {key}; choose from "
                                f"{sorted(names)}")
            if not isinstance(table, dict):
                raise GridError(f"{where}: {key}.{name} must be a table")
        return {name: _flags(t, f"{where} [{key}.{name}]", skip)
                for name, t in found.items()}

    train = _flags(_table(doc, "train", where), f"{where} [train]")
    tasks = tables("task", skip=("bins",))
    per_bins = tables("bins")
    task_bins = {task: _list(doc["task"][task], "bins", int, f"{where} [task.{task}]")
                 for task in tasks}
    every_bins = sorted({b for bins in task_bins.values() for b in bins})
    for name in per_bins:  # [bins.036] would never match a run's "36": its flags silently lost
        if name not in map(str, every_bins):
            raise GridError(f"{where}: [bins.{name}] names no bin count of the grid's tasks; "
                            f"choose from {every_bins} (written as [bins.{every_bins[0]}])")
    families = tables("family", [p for p in PLANNERS if not p.startswith("id-")])
    per_planner = tables("planner", PLANNERS)
    if not tasks:
        raise GridError(f"{where}: no [task.NAME] table (e.g. [task.cspace] bins = [18])")
    evaluate = _evaluate_table(_table(doc, "evaluate", where), where)
    exp = Path(out or doc.get("out") or Path("runs") / path.stem)
    specs, attrs = [], {}
    for task, task_flags in tasks.items():
        for label, bins, planner, k, seed in itertools.product(labels, task_bins[task], planners,
                                                               ks, seeds):
            name = f"{task_name(task, bins, label)}-{planner}-k{k}-s{seed}"
            argv = ["--data", data[label], "--bins", str(bins), "--planner", planner, "--k", str(k),
                    "--seed", str(seed),
                    *_argv(train, per_bins.get(str(bins), {}), task_flags,
                           families.get(planner.removeprefix("id-"), {}),
                           per_planner.get(planner, {})),
                    "--out", str(exp / name)]
            cfg = run_config(argv, data[label], attrs, f"{where}: {name}")
            specs.append(RunSpec(name, task, bins, label, planner, k, seed, tuple(argv),
                                exp / name, data[label], cfg.total_epochs, cfg))
    seen: dict[str, RunSpec] = {}
    for spec in specs:  # e.g. label "id" with planner "vin" and planner "id-vin"
        other = seen.setdefault(spec.name, spec)
        if other is not spec:
            raise GridError(
                f"{where}: two runs would share the directory {spec.name} (label {other.label!r}"
                f" planner {other.planner!r}, and label {spec.label!r} planner {spec.planner!r});"
                " rename a label")
    return Grid(path, text, exp, tuple(specs), bool(doc.get("average_k", True)), **evaluate)


def load(path: str | os.PathLike, out: str | None = None, seeds: list[int] | None = None
         ) -> Grid:
    """A grid file (`load_grid`) or a recipe, a file with [stage.NAME] tables (`recipes`)."""
    from arm_idp.lab import recipes

    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError):
        doc = {}  # load_grid says what is wrong
    if "stage" in doc:  # a grid has no [stage.NAME] tables
        return recipes.load_recipe(path, out, seeds=seeds)
    return load_grid(path, out, seeds)


def experiment_file(exp: Path) -> Path | None:
    """The file an experiment folder was run from: the grid.toml `run` wrote, else the one recipe
    it keeps under recipes/ (None when neither, or several recipes share the folder)."""
    if (exp / "grid.toml").is_file():
        return exp / "grid.toml"
    found = sorted((exp / "recipes").glob("*.toml"))
    return found[0] if len(found) == 1 else None


def _image_attrs(data: str) -> dict[str, Any]:
    """A data file's attributes (the default image size before it is made: --print-commands)."""
    from arm_idp.datafile.format import DatasetError, file_attrs, open_checked
    from arm_idp.world.scene import IMAGE_SIZE

    try:
        with open_checked(data) as f:
            return file_attrs(f)
    except DatasetError:
        return {"image_size": IMAGE_SIZE}
