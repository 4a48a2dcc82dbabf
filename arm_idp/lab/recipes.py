"""Recipes: one published result re-made by one command, stage after stage.

    python -m arm_idp.experiments run recipes/cspace-36.toml --jobs 2

A recipe file holds the data file, the seeds and the stages in the order they run, each
[stage.NAME] a table of train flags (TrainConfig's field names, as in a grid's [train]). A stage
starts from an earlier one with init_planner = "NAME" / init_mapper = "NAME": that stage's run of
the same seed; published = "FOLDER" names the run under results/ it re-makes (tested to be its
flags). Every stage of every seed is an ordinary `train` run, OUT/NAME-sSEED (OUT: the
recipe's `out`, default runs/recipes, so recipes that share stages share their runs), driven by
the grid runner (`experiments`): a finished stage is skipped, an interrupted one resumed, a stage
trained with other flags than the recipe now gives refused, a failed or diverged one reported and
the stages after it not run. [evaluate] (executed, dynamic, k_scale, bins, as in a grid) evaluates
the last stage of each seed. Each stage's record (the recipe, the stage, its seed, the chain of
commands that made it) is kept in OUT/logs/NAME.recipe.json; `publish` copies it as recipe.json.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from arm_idp.config import atomic_write_text

RECIPE_FILE = "recipe.json"  # the record `publish` copies into a published run
_TOP_KEYS = ("description", "out", "data", "seeds", "evaluate", "stage")
_REFS = ("init_planner", "init_mapper")  # flags that name a stage of the recipe
_SET_BY_RECIPE = ("seed", "out", "threads")
DEFAULT_OUT = Path("runs/recipes")


def is_recipe(doc: dict) -> bool:
    """A TOML document is a recipe when it has [stage.NAME] tables (a grid has none)."""
    return "stage" in doc


def _stage_order(stages: dict[str, dict], where: str) -> list[str]:
    """The stages in file order, after checking that each starts from an earlier one."""
    from arm_idp.lab.grid import GridError

    names = list(stages)
    for name, table in stages.items():
        for ref in _REFS:
            source = table.get(ref)
            if source is None:
                continue
            if not isinstance(source, str) or source not in stages:
                raise GridError(f"{where}: stage {name}: {ref} = {source!r} names no stage of the "
                                f"recipe (its stages: {', '.join(names)})")
            if names.index(source) >= names.index(name):  # a cycle, or a stage run too early
                raise GridError(f"{where}: stage {name}: {ref} = {source!r} names a stage that "
                                f"does not run before it (stages run in file order: "
                                f"{', '.join(names)}); a recipe has no cycles")
    return names


def _check_data(data: str, stage: str, bins: int, image_size: int | None, where: str) -> int:
    """The data file's image size, after checking that it stores the stage's bins (and the image
    size of the mapper the stage starts from)."""
    from arm_idp.datafile.format import DatasetError, file_attrs, open_checked
    from arm_idp.lab.grid import GridError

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
                seeds: list[int] | None = None) -> Any:
    """Reads a recipe into a Grid of its runs (one per stage and seed, each after the stages it
    starts from; `Grid.final` the runs [evaluate] evaluates).

    Raises:
        GridError: one line naming the recipe, the stage and the value: an unknown key or flag,
            a stage that starts from no earlier stage, bins or images the data file lacks.
    """
    import dataclasses

    from arm_idp.lab.grid import (
        Grid,
        GridError,
        RunSpec,
        _argv,
        _evaluate_table,
        _flags,
        _list,
        _table,
        _train_config,
        check_run_config,
        read_toml,
    )
    from arm_idp.learn import TrainConfig

    path, where = Path(path), str(path)
    text, doc = read_toml(path, "recipe", _TOP_KEYS)
    data = doc.get("data")
    if not isinstance(data, str):
        raise GridError(f"{where}: data = \"FILE.h5\" (the dataset every stage trains on) is "
                        "missing")
    seeds = seeds or _list(doc, "seeds", int, where, [0])
    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    flags = _stage_tables(_table(doc, "stage", where), where)
    order = _stage_order(flags, where)
    executed, dynamic, k_scale, eval_bins = _evaluate_table(_table(doc, "evaluate", where), where)
    exp = Path(out or doc.get("out") or DEFAULT_OUT)
    specs, records, image_sizes, attrs = [], {}, {}, {}
    for seed in seeds:
        for stage in order:
            name = f"{stage}-s{seed}"
            table = dict(flags[stage])
            table_data = table.pop("data", data)
            refs = {ref: table.pop(ref) for ref in _REFS if ref in table}
            published = table.pop("published", None)
            if published is not None and not isinstance(published, str):
                raise GridError(f"{where}: stage {stage}: published = {published!r} must name "
                                "a folder under results/, e.g. \"fixed-point/i16-n18-k120\"")
            stage_flags = _flags(table, f"{where} [stage.{stage}]", fields,
                                 reserved=("out", "seed", "threads", "data"))
            argv = ["--data", str(table_data), "--seed", str(seed), *_argv(stage_flags)]
            for ref, source in refs.items():
                argv += ["--" + ref.replace("_", "-"), str(exp / f"{source}-s{seed}")]
            argv += ["--out", str(exp / name)]
            try:
                cfg = _train_config(argv)
                check_run_config(cfg, str(table_data), attrs)
            except (GridError, TypeError, ValueError) as e:
                raise GridError(f"{where}: stage {stage}: {e}") from None
            if check_data:
                mapper_from = refs.get("init_mapper")
                image_sizes[stage] = _check_data(str(table_data), stage, cfg.bins,
                                                 image_sizes.get(mapper_from), where)
            after = tuple(f"{source}-s{seed}" for source in refs.values())
            k = _start_k(cfg, refs, seed, specs)
            spec = RunSpec(name, stage, cfg.bins, f"s{seed}", cfg.planner, k, seed,
                           tuple(argv), exp / name, str(table_data), cfg.total_epochs, cfg,
                           after=after)
            specs.append(spec)
            chain = {c["run"]: c for source in refs.values()  # a stage reached twice: once
                     for c in records[f"{source}-s{seed}"]["chain"]}
            chain = list(chain.values())
            chain.append({"stage": stage, "run": name,
                          "command": ["python", "-m", "arm_idp.train", *argv]})
            records[name] = {"recipe": where, "stage": stage, "seed": seed, "chain": chain,
                             **({"published": published} if published else {})}
    final = tuple(f"{order[-1]}-s{seed}" for seed in seeds)
    return Grid(path, text, exp, tuple(specs), False, executed, dynamic, k_scale, eval_bins,
                kind="recipe", final=final, records=records)


def _stage_tables(stages: dict, where: str) -> dict[str, dict]:
    """{stage: its table, keys in snake case} of a recipe's [stage.NAME] tables."""
    from arm_idp.lab.grid import GridError

    if not stages:
        raise GridError(f"{where}: no [stage.NAME] table")
    flags: dict[str, dict] = {}
    for name, table in stages.items():
        if not isinstance(table, dict):
            raise GridError(f"{where}: stage.{name} must be a table")
        bad = [k for k in table if k.replace("-", "_") in _SET_BY_RECIPE]
        if bad:
            raise GridError(f"{where}: stage {name}: {bad[0]} is set by the recipe itself "
                            "(seeds, out), not by a stage")
        flags[name] = {k.replace("-", "_"): v for k, v in table.items()}
    return flags


def _start_k(cfg: Any, refs: dict[str, str], seed: int, specs: list) -> int:
    """The K a stage's planner is built with, as train resolves it: --k, else the K the stage it
    starts from ended with (scaled by bins when the bins differ), else the planner's default."""
    from arm_idp import runs
    from arm_idp.lab.state import final_k
    from arm_idp.nets.planners import PLANNERS

    if cfg.k is not None:
        return cfg.k
    source = refs.get("init_planner")
    if source is not None:
        upstream = next(s for s in specs if s.name == f"{source}-s{seed}")
        return runs.scaled_k(final_k(upstream), upstream.bins, cfg.bins)
    return PLANNERS[cfg.planner].config_cls().k


def write_records(grid: Any) -> None:
    """OUT/logs/NAME.recipe.json for each stage: its record, with every recipe that ran it."""
    for name, record in grid.records.items():
        path = grid.out / "logs" / f"{name}.recipe.json"
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = {}
        recipes = sorted({*old.get("recipes", []), record["recipe"]})
        doc = {"recipes": recipes, **{k: v for k, v in record.items() if k != "recipe"}}
        if doc != old:
            atomic_write_text(json.dumps(doc, indent=2) + "\n", path)


def record_of(run_dir: str | os.PathLike) -> Path | None:
    """The recipe record of a run a recipe made (OUT/logs/NAME.recipe.json), or None."""
    run_dir = Path(run_dir)
    path = run_dir.parent / "logs" / f"{run_dir.name}.recipe.json"
    return path if path.is_file() else None
