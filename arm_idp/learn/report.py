"""What a run prints: the stages ahead with their estimated minutes (`stage_plan`, `plan_text`),
the one warning of a planner off its fixed point, and each epoch's line."""

from __future__ import annotations

from typing import Any

from arm_idp.learn.config import STAGES, UNCONVERGED_WARN, TrainConfig

# Seconds per sample on one core of this project's 2-core AMD EPYC beside another run: a planner
# step per C-space cell and iteration, a mapper step per cell, validation a third of a step. A
# first guess: each epoch line's `eta` rescales it by the seconds measured so far.
_PLANNER_S_PER_CELL_ITER = 1.0e-6
_MAPPER_S_PER_CELL = 4e-5
_VAL_SHARE = 1 / 3


def stage_plan(cfg: TrainConfig, k: int, n_train: int, n_val: int) -> list[tuple[str, int, float]]:
    """(stage, epochs, estimated seconds) of each stage the run has, in order; `k`: the planner's
    K before --schedule's factors."""
    plan = []
    for stage, epochs in zip(STAGES, cfg.stage_epochs()):
        first = cfg.stage_span(stage)[0]
        seconds = 0.0
        for epoch in range(first, first + epochs):
            *_, k_factor, pool = cfg.phase(epoch)
            cells = (cfg.bins * cfg.upsample * cfg.tile // pool) ** 2
            planner = _PLANNER_S_PER_CELL_ITER * cells * k * k_factor
            mapper = _MAPPER_S_PER_CELL * cfg.bins ** 2 if cfg.mapper is not None else 0.0
            step = {"planner": planner, "mapper": mapper, "joint": planner + mapper}[stage]
            seconds += n_train * step + n_val * _VAL_SHARE * (planner + (stage != "planner")
                                                               * mapper)
        if epochs:
            plan.append((stage, epochs, seconds))
    return plan


def plan_text(cfg: TrainConfig, plan: list[tuple[str, int, float]]) -> str:
    """The stages ahead for a run's first lines: each stage's epochs and what it measures."""
    measures = {"planner": "the planner on the true C-space", "mapper": "the mapper alone "
                "(IoU, mapper + planner and mapper + BFS success)", "joint": "mapper and planner "
                "together"}
    what = measures if cfg.mapper is not None else {"planner": "the planner"}
    text = "; ".join(f"{stage} {epochs} epoch{'s' * (epochs != 1)} ({what[stage]})"
                     for stage, epochs, _ in plan)
    if cfg.planner_schedule != "constant":
        text += f"; --schedule {cfg.planner_schedule}"
        first, count = cfg.stage_span("planner")
        coarse = sum(cfg.phase(e)[3] > 1 for e in range(first, first + count))
        if coarse:
            text += f" (its first {coarse} epochs on grids pooled to {cfg.bins // 2} bins)"
    minutes = sum(seconds for *_, seconds in plan) / 60
    return (f"stages: {text}; about {minutes:.0f} min on one core of a 2-core CPU like this "
            "project's, beside another run (each epoch line gives its eta)")


def unconverged_warning(val: dict[str, float], cfg: TrainConfig, k: int) -> str | None:
    """The run's one warning, from the planner stage's last validation: more than
    UNCONVERGED_WARN of the samples missed the forward tolerance within K, else None. Only the
    last epoch's forward solve is judged: a schedule reaches the fixed point at its end
    (docs/methods.md)."""
    converged = val.get("fwd_converged")
    if converged is None or 1 - converged <= UNCONVERGED_WARN:
        return None
    return (f"warning: the planner is not at its fixed point: {1 - converged:.1%} of the "
            f"validation samples missed the forward tolerance within K {k} (above "
            f"{UNCONVERGED_WARN:.0%}), so its plans may change with K (`evaluate --k {k} {2 * k}` "
            "compares them); train with --schedule fixed-point and --jac-weight, or longer")


def epoch_summary(row: dict[str, Any], total: int, cspace_of_workspace: bool = False) -> str:
    """The one-line progress print of a metrics.jsonl row (`cspace_of_workspace`: the planner
    stage of a workspace run, validated on the true C-space)."""
    def f(key: str, fmt: str = "{:.4f}") -> str:
        v = row.get(key)
        return "-" if v is None else fmt.format(v)

    coarse = f" at {row['bins']} bins" if row.get("pooled") else ""
    text = (f"epoch {row['epoch']}/{total} [{row['stage']}{coarse}] loss {f('train/loss')} "
            f"val success{' (true C-space)' if cspace_of_workspace else ''} "
            f"{f('val/success', '{:.2%}')} optimal {f('val/optimal', '{:.2%}')}")
    optional = {  # each part shown when its first key is in the row
        "val/bfs_success": f" mapper+BFS {f('val/bfs_success', '{:.2%}')}",
        "val/mapper_iou_pooled": f" iou pooled {f('val/mapper_iou_pooled', '{:.3f}')} "
                                 f"per-scene {f('val/mapper_iou_per_scene', '{:.3f}')}",
        "train/fwd_iters": f" fwd {f('train/fwd_iters', '{:.1f}')} it res "
                           f"{f('train/fwd_residual', '{:.1e}')}",
        "train/fwd_unconverged": f" unconv {f('train/fwd_unconverged', '{:.1%}')}",
        "val/fwd_converged": f" val met tol {f('val/fwd_converged', '{:.1%}')}",
        "train/bwd_iters": f" bwd {f('train/bwd_iters', '{:.1f}')} it",
    }
    text += "".join(part for key, part in optional.items() if row.get(key) is not None)
    return text + f" | {row['train/seconds']:.1f}s"
