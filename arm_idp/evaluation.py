"""The one evaluation engine: how a run chooses its actions (its planner, or BFS on its mapper's
map), the metrics of a loader on the true C-space (docs/spec.md §4), and the evaluation document
that train's test.json and every `evaluate` JSON share (`document`), which `verify`, `collect`
and the tables read; and one `evaluate` run's settings (`EvalConfig`), output name and document.

Document keys: run, checkpoint (best / last), epoch, policy, planner, mapper, bins, trained_bins,
k, trained_k, tol, data, split, limit, samples, seconds, then the metrics of `evaluate_loader`;
`evaluate --mapper-from` adds mapper_run, `--executed` executed (MuJoCo) and executed_dynamic;
train's test.json adds val_success, epochs_done (`runs.current_test`) and diverged (when the run
stopped diverging).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from arm_idp.config import default_threads, show_progress
from arm_idp.datafile.format import SPLITS
from arm_idp.nets.metrics import (action_set_loss, mapper_metrics, policy_metrics, pooled_iou,
                                  torus_bfs)
from arm_idp.runs import Run, RunError
from arm_idp.world import expert

# how a run chooses its actions: the trained planner, or the classical baseline (BFS on the
# mapper's thresholded map); `choose_actions` is the one place that tells them apart
POLICIES = ("planner", "bfs")


def _batched(batch: dict[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    """Moves a batch to `device`; a single sample (occupancy (1, n, n)) gains a batch axis."""
    single = batch["occupancy"].dim() == 3
    return {k: (v[None] if single else v).to(device) for k, v in batch.items()
            if isinstance(v, Tensor)}


def planner_input(mapper: nn.Module | None, batch: dict[str, Tensor]
                  ) -> tuple[Tensor, Tensor | None]:
    """(the occupancy the planner sees, the mapper's logits or None): the true C-space, or
    sigmoid(mapper(image)) (docs/spec.md §8); training, evaluation and prediction all call it."""
    if mapper is None:
        return batch["occupancy"], None
    if "workspace" not in batch:
        raise RunError("this run has a mapper but the batch holds no workspace image")
    logits = mapper(batch["workspace"])
    return torch.sigmoid(logits), logits


def bfs_actions(occupancy: Tensor, goal: Tensor) -> Tensor:
    """The classical baseline: the BFS expert's lowest optimal action (docs/spec.md §4) on the
    map `occupancy` (probabilities, occupied above 0.5), 0 where it offers no path. The goal
    cell counts as free whatever the map says: the task names it, so it is reachable."""
    occ = occupancy.reshape(-1, *occupancy.shape[-2:]).clone()
    g = goal.reshape(-1, 2).long()
    occ[torch.arange(len(g)), g[:, 0], g[:, 1]] = 0.0
    dist = torus_bfs(occ, g).cpu().numpy()
    opt = np.stack([expert.optimal_actions(d) for d in dist])
    return torch.from_numpy(expert.expert_actions(opt)).to(occupancy.device)


def choose_actions(planner: nn.Module, mapper: nn.Module | None, b: dict[str, Tensor],
                   policy: str = "planner") -> dict[str, Any]:
    """The one place a run's actions are chosen, for evaluation, prediction and execution, on
    batch `b`: the planner's argmax, or "bfs" (`bfs_actions` on a mapper's map; on the true
    C-space the expert is the label itself). A dict of "actions" (B, n, n), "logits" (None for
    bfs), "occupancy_in" (what the policy saw), "mapper_logits" (or None) and "info"."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose from {list(POLICIES)}")
    if policy == "bfs" and mapper is None:
        raise RunError("policy bfs plans on a mapper's C-space, and this run has no mapper")
    occ_in, m_logits = planner_input(mapper, b)
    if policy == "bfs":
        actions, logits, info = bfs_actions(occ_in, b["goal"]), None, {}
    else:
        logits, info = planner(occ_in, b["goal_map"])
        actions = logits.argmax(1)
    return {"actions": actions, "logits": logits, "occupancy_in": occ_in,
            "mapper_logits": m_logits, "info": info}


@torch.no_grad()
def predict(run: Run, batch: dict[str, Tensor], policy: str = "planner") -> dict[str, Any]:
    """`choose_actions` of a reloaded run on ArmDataset sample(s) `batch` (batched or one)."""
    return choose_actions(run.planner, run.mapper, _batched(batch, run.device), policy)


def predict_actions(run: Run, batch: dict[str, Tensor], policy: str = "planner") -> Tensor:
    """(B, n, n) int64 actions of `policy`, through the mapper when the run has one."""
    return predict(run, batch, policy=policy)["actions"]


@torch.no_grad()
def evaluate_loader(planner: nn.Module, mapper: nn.Module | None,
                    loader: Iterable[dict[str, Tensor]], device: torch.device, *,
                    oracle: bool = True, progress: Any | None = None, policy: str = "planner"
                    ) -> dict[str, float]:
    """Mean metrics over a loader, always on the TRUE C-space (docs/spec.md §8): success,
    optimal, episode_success, episode_optimal, loss, fwd_iters, fwd_residual, fwd_converged (IDP:
    the share that met the tolerance within K); with a mapper mapper_accuracy, mapper_iou_pooled
    (over every cell), mapper_iou_per_scene (an all-free scene predicted all free: 1.0),
    mapper_bce and with `oracle` oracle_success / oracle_optimal (the planner on the true
    C-space). "bfs" has no logits: no loss, solver statistics or oracle."""
    was = [(m, m.training) for m in (planner, mapper) if m is not None]
    for m, _ in was:
        m.eval()
    sums: dict[str, float] = {}
    count = 0
    inter = union = 0.0  # occupied-cell counts over the whole loader (pooled IoU)

    def add(key: str, values: Tensor | float, weight: int) -> None:
        per_sample = isinstance(values, Tensor) and values.dim() > 0  # else a batch mean
        v = float(values.float().sum()) if per_sample else float(values) * weight
        sums[key] = sums.get(key, 0.0) + v

    for batch in loader:
        b = _batched(batch, device)
        bsz = b["occupancy"].shape[0]
        chosen = choose_actions(planner, mapper, b, policy)
        logits, info, m_logits = chosen["logits"], chosen["info"], chosen["mapper_logits"]
        for key, v in policy_metrics(chosen["actions"], b["occupancy"], b["goal"],
                                     start=b["start"], dist=b["dist"]).items():
            add(key, v, bsz)
        if logits is not None:
            add("loss", action_set_loss(logits, b["opt_actions"], b["dist"]), bsz)
        for key in ("fwd_iters", "fwd_residual", "fwd_converged"):  # converged: IDP only
            if info.get(key) is not None:
                add(key, float(torch.as_tensor(info[key], dtype=torch.float32).mean()), bsz)
        if m_logits is not None:
            mm = mapper_metrics(m_logits, b["occupancy"])
            add("mapper_accuracy", mm["accuracy"], bsz)
            add("mapper_iou_per_scene", mm["iou"], bsz)
            inter += float(mm["intersection"].sum())
            union += float(mm["union"].sum())
            bce = torch.nn.functional.binary_cross_entropy_with_logits(m_logits, b["occupancy"])
            add("mapper_bce", bce, bsz)
            if oracle and logits is not None:
                logits_o, _ = planner(b["occupancy"], b["goal_map"])
                po = policy_metrics(logits_o.argmax(1), b["occupancy"], b["goal"], dist=b["dist"])
                add("oracle_success", po["success"], bsz)
                add("oracle_optimal", po["optimal"], bsz)
        count += bsz
        if progress is not None:
            progress.update(1)
    for m, mode in was:
        m.train(mode)
    if count == 0:
        raise RunError("evaluation loader is empty")
    out = {k: v / count for k, v in sums.items()}
    if mapper is not None:  # a ratio of sums, not a mean of per-batch ratios
        out["mapper_iou_pooled"] = pooled_iou(inter, union)
    return out


def result_text(doc: dict[str, Any]) -> str:
    """The people's summary of an evaluation result (evaluate_loader's keys), in %."""
    text = (f"success {doc['success']:.2%} optimal {doc['optimal']:.2%} "
            f"episode {doc['episode_success']:.2%}")
    if doc.get("mapper_iou_pooled") is not None:
        text += (f" | mapper acc {doc['mapper_accuracy']:.2%} iou pooled "
                 f"{doc['mapper_iou_pooled']:.3f} per-scene {doc['mapper_iou_per_scene']:.3f}")
    return text


def finite_or_none(x: float | None) -> float | None:
    """JSON has no NaN: non-finite floats become None."""
    return None if x is None or not math.isfinite(x) else x


def document(run: Run, metrics: dict[str, float], *, data: str, split: str, samples: int,
             seconds: float, checkpoint: str = "best", policy: str = "planner",
             limit: int | None = None, **extra: Any) -> dict[str, Any]:
    """The evaluation document of `run` (its planner at the K and resolution it was loaded
    with) scored `metrics` on `samples` scenes of `split` of `data`; `extra` keys follow."""
    planner = run.planner
    return {
        "run": str(run.path), "checkpoint": checkpoint, "epoch": run.checkpoint["epoch"],
        "policy": policy, "planner": planner.name if policy == "planner" else None,
        "mapper": None if run.mapper is None else run.mapper.name,
        "bins": run.bins, "trained_bins": run.trained_bins,
        "k": planner.config.get("k") if policy == "planner" else None,
        "trained_k": run.checkpoint["planner_config"].get("k"),
        "tol": planner.config.get("tol") if planner.implicit else None,
        "data": str(data), "split": split, "limit": limit, "samples": samples, "seconds": seconds,
        **{key: finite_or_none(v) for key, v in metrics.items()},
        **extra,
    }


def upgraded(doc: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """`doc` in today's keys and order: what an older train's test.json lacked comes from the
    run's config.json, as train tested (best.pt, trained K and tolerance, the whole test split)."""
    p = config["planner"]
    known = {"run": config["train"]["out"], "checkpoint": "best", "epoch": None,
             "policy": "planner", "planner": p["name"],
             "mapper": (config.get("mapper") or {}).get("name"), "bins": p["bins"],
             "trained_bins": p["bins"], "k": None, "trained_k": p["config"].get("k"),
             "tol": p["config"].get("tol") if p["name"].startswith("id-") else None,
             "data": config["train"]["data"], "split": "test", "limit": None}
    out = {**{k: doc.get(k, v) for k, v in known.items()}, **doc}
    out["checkpoint"] = out["checkpoint"].removesuffix(".pt")  # test.json said "best.pt"
    return out


# --------------------------------------------------------------------------- `evaluate`'s runs
@dataclass(frozen=True)
class EvalConfig:
    """The settings of one `python -m arm_idp.evaluate` (each a flag of it)."""

    run: str | None = field(default=None, metadata={
        "help": "run directory (arm_idp.train --out)", "required": True})
    split: str = field(default="test", metadata={"help": f"one of {list(SPLITS)}"})
    k: tuple[int, ...] = field(default=(), metadata={
        "help": "test-time K, forward iterations; several values sweep K, one JSON each "
                "(default: the trained K, scaled by --bins / trained bins)"})
    bins: int | None = field(default=None, metadata={
        "help": "plan these n-bin grids of --data with a C-space run trained at another "
                "resolution (default: the run's)"})
    tol: float | None = field(default=None, metadata={
        "help": "forward tolerance of an id- planner (default: the trained one; 0: exactly K "
                "iterations)"})
    checkpoint: str = field(default="best", metadata={"help": "best or last"})
    policy: str = field(default="planner", metadata={
        "help": f"one of {list(POLICIES)}: the trained planner, or BFS on the mapper's map "
                "thresholded at 0.5 (runs with a mapper)"})
    data: str | None = field(default=None, metadata={"help": "dataset file (default: the run's)"})
    mapper_from: str | None = field(default=None, metadata={
        "help": "plan behind the mapper of this workspace run, on the images: the workspace task "
                "for a C-space run (the mapper's bins must be the planned ones)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu, cuda"})
    batch_size: int = field(default=64, metadata={"help": "evaluation batch size"})
    limit: int | None = field(default=None, metadata={
        "help": "only the first N samples of the split (default: all)"})
    executed: int = field(default=0, metadata={
        "help": "also execute the first N plans in MuJoCo (0: off)"})
    dynamic: bool = field(default=False, metadata={
        "help": "executed success with mj_step dynamics"})
    json: str | None = field(default=None, metadata={
        "help": "output JSON path (default: RUN/eval-...json, named by the flags)"})
    force: bool = field(default=False, metadata={"help": "replace an existing output JSON"})
    no_progress: bool = field(default=False, metadata={"help": "no progress bar"})
    threads: int | None = field(default=None, metadata={
        "help": "torch intra-op threads of this process (default: half the usable cores, at "
                f"least 1; here {default_threads()})"})


def default_output(run_path: Path, cfg: EvalConfig, k: int | None, data: str, run_data: str,
                   bins: int | None = None) -> Path:
    """RUN/eval-....json named by every setting that changes the result (docs/cli.md), so that one
    evaluation never takes another's file (`bins`: None at the trained one)."""
    tags = [f"k{k}" if cfg.policy == "planner" else cfg.policy,
            f"tol{cfg.tol:g}" if cfg.tol is not None else "",
            f"n{bins}" if bins is not None else "",
            f"data-{Path(data).stem}" if Path(data).resolve() != Path(run_data).resolve() else "",
            f"limit{cfg.limit}" if cfg.limit is not None else "",
            f"mapper-{Path(cfg.mapper_from).name}" if cfg.mapper_from is not None else "",
            f"executed{cfg.executed}" if cfg.executed else "",
            "dynamic" if cfg.executed and cfg.dynamic else ""]
    name = "-".join(["eval", cfg.split, cfg.checkpoint, *filter(None, tags)])
    return run_path / f"{name}.json"


def executed_success(run: Run, data: str, cfg: EvalConfig, device: str) -> dict[str, Any]:
    """MuJoCo executed success (docs/spec.md §4) of the run's first `cfg.executed` plans on
    `cfg.split`, planned by `cfg.policy`."""
    from arm_idp import motion  # local: mujoco is only needed with --executed

    return motion.evaluate_executed(
        data, cfg.split, run.bins, count=cfg.executed, run=run, dynamic=cfg.dynamic,
        device=device, progress=not cfg.no_progress, run_policy=cfg.policy)


def evaluate_run(cfg: EvalConfig, run: Run, data: str, loader: Any, device: torch.device
                 ) -> dict[str, Any]:
    """The evaluation document of `run` over `loader` (a split of `data`): loader metrics,
    then, with cfg.executed, MuJoCo execution."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    with tqdm(total=len(loader), desc=f"evaluate {cfg.split}", unit="batch", leave=False,
              disable=not show_progress(not cfg.no_progress), dynamic_ncols=True) as bar:
        metrics = evaluate_loader(run.planner, run.mapper, loader, device,
                                  oracle=run.mapper is not None, progress=bar, policy=cfg.policy)
    doc = document(run, metrics, data=data, split=cfg.split, samples=len(loader.dataset),
                   seconds=time.perf_counter() - t0, checkpoint=cfg.checkpoint,
                   policy=cfg.policy, limit=cfg.limit,
                   **({} if cfg.mapper_from is None else {"mapper_run": cfg.mapper_from}))
    if cfg.executed:
        t1 = time.perf_counter()
        doc["executed"] = executed_success(run, data, cfg, str(device))
        doc["executed"]["seconds"] = time.perf_counter() - t1
        doc["executed_dynamic"] = cfg.dynamic
    return doc


def summary_line(doc: dict[str, Any], run: Run) -> str:
    """One line of an evaluation document: who planned, the split, the metrics, the share of
    converged forward solves, the true C-space success and MuJoCo execution where measured."""
    who = (f"{run.planner.name} n{run.bins} K={doc['k']}" if doc["policy"] == "planner"
           else f"{run.mapper.name} mapper + BFS n{run.bins}")
    if run.bins != run.trained_bins:
        who += f" (trained at n{run.trained_bins}, K={doc['trained_k']})"
    line = f"{who} {doc['split']} ({doc['samples']} scenes): {result_text(doc)}"
    if doc.get("fwd_converged") is not None:
        line += (f" | forward solve met tol {doc['tol']:g} in {doc['fwd_converged']:.2%} of "
                 f"samples, {doc['fwd_iters']:.1f} iterations")
    if doc.get("oracle_success") is not None:
        line += f" | true C-space success {doc['oracle_success']:.2%}"
    if "executed" in doc:
        ex, nan = doc["executed"], float("nan")
        line += (f" | executed {ex.get('executed_success', nan):.2%} (failed with contact "
                 f"{ex.get('contact', nan):.2%}, missed the goal without contact "
                 f"{ex.get('missed_goal', nan):.2%})")
    return line


def sweep_table(docs: list[dict[str, Any]]) -> str:
    """A Markdown table of a K sweep: per K %success, %optimal, the share of samples whose
    forward solve met the tolerance, and the mean forward iterations (docs/spec.md §7's
    judgement of an implicit planner: at its fixed point the rows agree)."""

    def pct(x: float | None) -> str:
        return "—" if x is None else f"{100 * x:.2f}"

    rows = ["| K | %success | %optimal | met tol | fwd iterations |", "|---|---|---|---|---|"]
    for d in docs:
        iters = "—" if d.get("fwd_iters") is None else f"{d['fwd_iters']:.1f}"
        rows.append(f"| {d['k']} | {pct(d['success'])} | {pct(d['optimal'])} | "
                    f"{pct(d.get('fwd_converged'))} | {iters} |")
    return "\n".join(rows)
