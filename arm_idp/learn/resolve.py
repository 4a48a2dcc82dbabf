"""`resolve`: the one check of a training config before anything is written, for `train`, grids
and recipes alike: it fills what the data file and the runs it starts from decide, checks the
planner's and mapper's configs without building either, and refuses in one ConfigError line."""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from pathlib import Path
from typing import Any

from arm_idp import runs
from arm_idp.config import check_field_types, default_threads, resolve_device
from arm_idp.learn.config import (TrainConfig, check_mapper, check_planner, mapper_kwargs,
                                  parse_opts, planner_kwargs)
from arm_idp.nets.mapper import canonical, config_cls, mapper_config, stored_name
from arm_idp.nets.planners import PLANNERS, planner_config


class ConfigError(ValueError):
    """A training config that cannot train (one line)."""


def resolve(cfg: TrainConfig, given: Collection[str] = (), *, resumed: bool = False,
            files: bool = True, attrs: dict[str, Any] | None = None
            ) -> tuple[TrainConfig, list[str]]:
    """(`cfg` checked, with what its files decide filled in; notes to print). `given`: the fields
    the user set (an unset --bins is the file's; an unset --planner or --k follows --init-planner).
    `resumed`: a saved run's config (it keeps its planner name). `files=False` (a grid or recipe
    whose files are not made yet) checks the config alone, the mapper against file `attrs`."""
    from arm_idp.dataset import DatasetError

    notes: list[str] = []
    try:
        if files:
            cfg, attrs = _check_data(cfg, given, resumed, notes)
        cfg = dataclasses.replace(cfg, threads=cfg.threads or default_threads())
        if cfg.planner not in PLANNERS and cfg.init_planner is None:
            raise ConfigError(f"unknown planner {cfg.planner!r}; choose from {sorted(PLANNERS)}")
        resolve_device(cfg.device)
        if cfg.planner in PLANNERS:  # the key and type it wants, not a failed comparison later
            check_field_types(PLANNERS[cfg.planner].config_cls,
                              parse_opts(cfg.planner_opt, "--planner-opt"), "--planner-opt")
        ck = None
        if files and cfg.init_mapper is not None:
            cfg = _init_mapper_config(cfg, given, attrs or {})
        elif cfg.mapper is not None and attrs is not None:  # a fresh one for the file's images
            try:  # each mapper checks its own options
                check_mapper(cfg, cfg.mapper, mapper_config(
                    name=cfg.mapper, bins=cfg.bins, **mapper_kwargs(cfg, attrs)))
            except (TypeError, ValueError) as e:
                msg = str(e)
                if isinstance(e, TypeError):  # an unknown key: say the known ones
                    keys = [f.name for f in dataclasses.fields(config_cls(cfg.mapper))]
                    msg += f" (its keys: {', '.join(keys)})"
                raise ConfigError(msg if msg.startswith("--") else f"--mapper-opt: {msg}") from e
        if files and cfg.init_planner is not None:
            try:
                ck = runs.read_checkpoint(Path(cfg.init_planner) / "best.pt")
            except runs.RunError as e:
                raise ConfigError(f"--init-planner: {e}") from None
            cfg, note = _init_planner_config(cfg, given, resumed, ck)
            notes += [note] if note else []
        try:  # every planner value is checked before any file is written
            base = None if ck is None else ck["planner_config"]  # its architecture, then flags
            check_planner(cfg, cfg.planner, planner_config(cfg.planner, cfg.bins, base,
                                                           **planner_kwargs(cfg)))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"bad planner config: {e}") from None
    except ConfigError:
        raise
    except (DatasetError, TypeError, ValueError) as e:  # RunError is a ValueError
        raise ConfigError(str(e)) from None
    return cfg, notes


def _check_data(cfg: TrainConfig, given: Collection[str], resumed: bool, notes: list[str]
                ) -> tuple[TrainConfig, dict[str, Any]]:
    """(config, the file's attributes): the file's bins when --bins is not given (said aloud),
    every split non-empty, with images for a workspace run."""
    from arm_idp.dataset import SPLITS, ArmDataset, DatasetError, choose_bins

    if not resumed and "bins" not in given:  # the card's gen --bins 36 case
        bins, note = choose_bins(cfg.data, None)
        cfg = dataclasses.replace(cfg, bins=bins)
        notes.append(note)
    workspace = cfg.mapper is not None or cfg.init_mapper is not None
    try:
        for split in SPLITS:
            ds = ArmDataset(cfg.data, split, cfg.bins, with_image=True if workspace else None)
            if len(ds) == 0:  # an empty split trains, validates or tests nothing
                raise ConfigError(f"{cfg.data}: the {split} split is empty; training needs "
                                  "train, val and test scenes")
    except DatasetError as e:
        msg = str(e)
        if workspace and "workspace" in msg:
            msg += (f" (--mapper {cfg.mapper} needs them)" if cfg.mapper
                    else " (--init-mapper needs them)")
        raise ConfigError(msg) from None
    return cfg, ds.attrs


def _init_planner_config(cfg: TrainConfig, given: Collection[str], resumed: bool,
                         ck: dict[str, Any]) -> tuple[TrainConfig, str]:
    """(config, a note or ""): the planner of --init-planner's checkpoint `ck` (or --planner,
    the other form of its family: `convgppn` and `id-convgppn` share their parameters) and, at
    another resolution, its K scaled by bins / trained bins unless --k is given."""
    held = ck["planner_name"]
    family = held.removeprefix("id-")
    name = cfg.planner if resumed else held  # a resumed run keeps the name it chose
    if "planner" in given and not resumed:
        if cfg.planner.removeprefix("id-") != family or cfg.planner not in PLANNERS:
            raise ConfigError(
                f"--init-planner: {cfg.init_planner} holds a {held!r} planner; --planner "
                f"{cfg.planner!r} cannot start from it (choose {family!r} or 'id-{family}', "
                "or drop --planner)")
        name = cfg.planner
    note = ""
    trained_bins, trained_k = int(ck["planner_bins"]), int(ck["planner_config"]["k"])
    if trained_bins != cfg.bins and cfg.k is None:
        cfg = dataclasses.replace(cfg, k=runs.scaled_k(trained_k, trained_bins, cfg.bins))
        note = (f"--init-planner: {cfg.init_planner} was trained at {trained_bins} bins with "
                f"K={trained_k}; fine-tuning at {cfg.bins} bins with K={cfg.k} (scaled by "
                "bins; --k sets it)")
    return dataclasses.replace(cfg, planner=name), note


def _init_mapper_config(cfg: TrainConfig, given: Collection[str], attrs: dict[str, Any]
                        ) -> TrainConfig:
    """The config of a run whose mapper starts from --init-mapper's best.pt, which must fit
    --bins and the file's images (`attrs`); its config travels with its weights."""
    try:
        ck = runs.read_checkpoint(Path(cfg.init_mapper) / "best.pt")
    except runs.RunError as e:
        raise ConfigError(f"--init-mapper: {e}") from None
    if ck.get("mapper") is None:
        raise ConfigError(f"--init-mapper: {cfg.init_mapper} is a C-space run; it holds no mapper")
    name = stored_name(ck["mapper_name"], ck["mapper_config"])
    if "mapper" in given and canonical(cfg.mapper) != name:
        raise ConfigError(f"--init-mapper: {cfg.init_mapper} holds a {name!r} mapper; --mapper "
                          f"{cfg.mapper!r} cannot start from it (drop --mapper)")
    if "mapper_opt" in given:  # on --resume the changed-flags check refused it already
        raise ConfigError(f"--mapper-opt: the mapper's config comes from --init-mapper "
                          f"{cfg.init_mapper} ({ck['mapper_config']})")
    if int(ck["planner_bins"]) != cfg.bins:
        raise ConfigError(f"--init-mapper: {cfg.init_mapper}'s mapper outputs "
                          f"{ck['planner_bins']}-bin maps, not --bins {cfg.bins}")
    try:
        mapper = mapper_config(bins=cfg.bins, name=name, **ck["mapper_config"])
        check_mapper(cfg, name, mapper)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"--init-mapper: {e}") from None
    if mapper.image_size != int(attrs["image_size"]):
        raise ConfigError(f"--init-mapper: {cfg.init_mapper}'s mapper takes "
                          f"{mapper.image_size}-pixel images, {cfg.data} holds "
                          f"{attrs['image_size']}-pixel ones")
    return dataclasses.replace(cfg, mapper=name)
