"""Recipes: one published result re-made by one command, stage after stage, each stage of each
seed an ordinary `train` run driven by the grid runner (docs/experiments.md, "Recipes")."""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path
from typing import Any

from arm_idp import runs
from arm_idp.config import atomic_write_text
from arm_idp.lab.grid import (Grid, GridError, RunSpec, _argv, _evaluate_table, _flags, _list,
                              _table, read_toml, run_config)
from arm_idp.lab.state import final_k, read_json

RECIPE_FILE = "recipe.json"  # the record `publish` copies into a published run
_TOP_KEYS = ("description", "out", "data", "seeds", "evaluate", "stage")
_REFS = ("init_planner", "init_mapper")  # flags that name a stage of the recipe
_SET_BY_RECIPE = ("seed", "out", "threads")
DEFAULT_OUT = Path("runs/recipes")  # shared, so recipes that share stages share their runs


def _stages(stages: dict, where: str) -> dict[str, dict]:
    """{stage: its table, keys in snake case} of a recipe's [stage.NAME] tables, in file order
    (the order they run in), after checking that each starts only from earlier stages."""
    if not stages:
        raise GridError(f"{where}: no [stage.NAME] table")
    for name, table in stages.items():
        if not isinstance(table, dict):
            raise GridError(f"{where}: stage.{name} must be a table")
        bad = [k for k in table if k.replace("-", "_") in _SET_BY_RECIPE]
        if bad:
            raise GridError(f"{where}: stage {name}: {bad[0]} is set by the recipe itself "
                            "(seeds, out), not by a stage")
    flags = {name: {k.replace("-", "_"): v for k, v in t.items()} for name, t in stages.items()}
    names = list(flags)
    for name, table in flags.items():
        for ref in _REFS:
            source = table.get(ref)
            if source is None:
                continue
            if not isinstance(source, str) or source not in flags:
                raise GridError(f"{where}: stage {name}: {ref} = {source!r} names no stage of the "
                                f"recipe (its stages: {', '.join(names)})")
            if names.index(source) >= names.index(name):  # a cycle, or a stage run too early
                raise GridError(f"{where}: stage {name}: {ref} = {source!r} names a stage that "
                                f"does not run before it (stages run in file order: "
                                f"{', '.join(names)}); a recipe has no cycles")
    return flags


def _check_data(data: str, stage: str, bins: int, image_size: int | None, where: str) -> int:
    """The data file's image size, after checking that it stores the stage's bins (and the image
    size of the mapper the stage starts from)."""
    from arm_idp.datafile.format import DatasetError, file_attrs, open_checked

    try:
        with open_checked(data) as f:
            attrs = file_attrs(f)
    except DatasetError as e:
        raise GridError(f"{where}: stage {stage}: {e} (python -m arm_idp.gen makes the file)"
                        ) from None
    stored = [int(b) for b in attrs["bins"]]
    if bins not in stored:
        raise GridError(f"{where}: stage {stage}: bins = {bins} is not in {data} (it holds "
                        f"{stored})")
    size = int(attrs["image_size"])
    if image_size is not None and size != image_size:
        raise GridError(f"{where}: stage {stage}: its mapper was trained on {image_size}-pixel "
                        f"images, {data} holds {size}-pixel ones")
    return size


def load_recipe(path: str | os.PathLike, out: str | None = None, check_data: bool = True,
                seeds: list[int] | None = None) -> Grid:
    """Reads a recipe into a Grid of its runs, one per stage and seed, each after the stages it
    starts from (`Grid.final`: the runs [evaluate] evaluates)."""
    path, where = Path(path), str(path)
    text, doc = read_toml(path, "recipe", _TOP_KEYS)
    data = doc.get("data")
    if not isinstance(data, str):
        raise GridError(f"{where}: data = \"FILE.h5\" (the dataset every stage trains on) is "
                        "missing")
    seeds = seeds or _list(doc, "seeds", int, where, [0])
    flags = _stages(_table(doc, "stage", where), where)
    order = list(flags)
    ev = _table(doc, "evaluate", where)
    evaluate = _evaluate_table(ev, where, extra=("stages",))
    evaluated = _list(ev, "stages", str, f"{where} [evaluate]", order[-1:])
    unknown = [s for s in evaluated if s not in flags]
    if unknown:
        raise GridError(f"{where}: [evaluate] stages: {unknown[0]!r} is no stage of the recipe "
                        f"(its stages: {', '.join(order)})")
    exp = Path(out or doc.get("out") or DEFAULT_OUT)
    specs, records, image_sizes, attrs = [], {}, {}, {}
    for seed, stage in itertools.product(seeds, order):
        name, table = f"{stage}-s{seed}", dict(flags[stage])
        table_data = str(table.pop("data", data))
        refs = {ref: f"{table.pop(ref)}-s{seed}" for ref in _REFS if ref in table}  # run names
        published = table.pop("published", None)
        if published is not None and not isinstance(published, str):
            raise GridError(f"{where}: stage {stage}: published = {published!r} must name "
                            "a folder under results/, e.g. \"fixed-point/i16-n18-k120\"")
        stage_flags = _flags(table, f"{where} [stage.{stage}]",
                             reserved=("out", "seed", "threads", "data"))
        argv = ["--data", table_data, "--seed", str(seed), *_argv(stage_flags)]
        for ref, run in refs.items():
            argv += ["--" + ref.replace("_", "-"), str(exp / run)]
        argv += ["--out", str(exp / name)]
        cfg = run_config(argv, table_data, attrs, f"{where}: stage {stage}")
        if check_data:
            image_sizes[name] = _check_data(table_data, stage, cfg.bins,
                                            image_sizes.get(refs.get("init_mapper")), where)
        upstream = next((s for s in specs if s.name == refs.get("init_planner")), None)
        planner = _stage_planner(cfg.planner, "planner" in table, upstream,
                                 f"{where}: stage {stage}")
        specs.append(RunSpec(name, stage, cfg.bins, f"s{seed}", planner,
                             _start_k(cfg, upstream), seed, tuple(argv), exp / name,
                             table_data, cfg.total_epochs, cfg, after=tuple(refs.values())))
        chain = {c["run"]: c for run in refs.values()  # a stage reached twice: once
                 for c in records[run]["chain"]}
        chain[name] = {"stage": stage, "run": name,
                       "command": ["python", "-m", "arm_idp.train", *argv]}
        records[name] = {"recipe": where, "stage": stage, "seed": seed,
                         "chain": list(chain.values()),
                         **({"published": published} if published else {})}
    final = tuple(f"{stage}-s{seed}" for seed, stage in itertools.product(seeds, evaluated))
    return Grid(path, text, exp, tuple(specs), False, **evaluate, kind="recipe", final=final,
                records=records)


def _stage_planner(planner: str, given: bool, upstream: RunSpec | None, where: str) -> str:
    """The planner a stage trains, as train resolves it: the one of the stage it starts from
    unless `planner` is given, which must then be of that one's family (`id-` or not)."""
    if upstream is None:
        return planner
    if not given:
        return upstream.planner
    if planner.removeprefix("id-") != upstream.family:
        raise GridError(f"{where}: planner {planner!r} cannot start from stage "
                        f"{upstream.task}'s {upstream.planner!r} planner (choose "
                        f"{upstream.family!r} or 'id-{upstream.family}', or drop planner)")
    return planner


def _start_k(cfg: Any, upstream: RunSpec | None) -> int:
    """The K a stage's planner is built with, as train resolves it: --k, else the K the run it
    starts from (`upstream`) ended with (scaled by bins when the bins differ), else the default."""
    from arm_idp.nets.planners import PLANNERS

    if cfg.k is not None:
        return cfg.k
    if upstream is not None:
        return runs.scaled_k(final_k(upstream), upstream.bins, cfg.bins)
    return PLANNERS[cfg.planner].config_cls().k


def write_records(grid: Grid) -> None:
    """OUT/logs/NAME.recipe.json for each stage: its record, with every recipe that ran it."""
    for name, record in grid.records.items():
        path = grid.out / "logs" / f"{name}.recipe.json"
        old = read_json(path) or {}
        recipes = sorted({*old.get("recipes", []), record["recipe"]})
        doc = {"recipes": recipes, **{k: v for k, v in record.items() if k != "recipe"}}
        if doc != old:
            atomic_write_text(json.dumps(doc, indent=2) + "\n", path)


def record_of(run_dir: str | os.PathLike) -> Path | None:
    """The recipe record of a run a recipe made (OUT/logs/NAME.recipe.json), or None."""
    run_dir = Path(run_dir)
    path = run_dir.parent / "logs" / f"{run_dir.name}.recipe.json"
    return path if path.is_file() else None
