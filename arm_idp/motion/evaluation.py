"""Executed success: per-scene reports, their summary, and policy evaluation on a dataset split."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable

import mujoco
import numpy as np

from arm_idp.config import git_commit, replace_when_done, show_progress, to_dict
from arm_idp.motion.execution import Execution, MotionConfig, execute_plan, load_model
from arm_idp.motion.path import Plan, expert_actions, plan_path
from arm_idp.motion.video import RenderConfig, render_video
from arm_idp.world.policy import as_numpy


def report(plan: Plan, execution: Execution, bins: int, optimal_length: int | None = None,
           **extra: Any) -> dict[str, Any]:
    """JSON-ready report of a plan and its execution. Success needs both the plan and the motion."""
    out = {"status": plan.status, "plan_reached_goal": plan.reached_goal, "bins": bins,
           "start": plan.cells[0].tolist(), "goal": list(plan.goal),
           "path_length": len(plan.cells) - 1, "optimal_length": optimal_length,
           "blocked_cell": list(plan.blocked_cell) if plan.blocked_cell else None,
           "path": plan.cells.tolist()}
    out.update(execution.summary())
    out["reached"] = bool(out["reached"] and plan.reached_goal)
    out["success"] = bool(out["success"] and plan.reached_goal)
    out.update(extra)
    return out


def replay_sample(mjcf: str, sample: dict[str, Any], actions: np.ndarray, bins: int,
                  dynamic: bool = False, config: MotionConfig = MotionConfig(),
                  ) -> tuple[Plan, Execution, dict[str, Any], mujoco.MjModel]:
    """Plans with the (n, n) policy `actions` on one `ArmDataset` item (tensors or arrays) and
    executes the plan on its scene's stored MJCF: (plan, execution, report, the prepared model)."""
    occupancy = _occupancy(sample, bins)
    start, goal = as_numpy(sample["start"]).astype(int), as_numpy(sample["goal"]).astype(int)
    plan = plan_path(as_numpy(actions).reshape(bins, bins), occupancy, start, goal)
    model = load_model(mjcf, config)
    execution, _ = execute_plan(mjcf, plan, bins, dynamic, config, model)
    optimal = int(as_numpy(sample["dist"])[tuple(start)])
    return plan, execution, report(plan, execution, bins, optimal), model


def replay_video(mjcf: str, sample: dict[str, Any], actions: np.ndarray, bins: int,
                 out: str | Path, *, dynamic: bool, motion_cfg: MotionConfig,
                 render_cfg: RenderConfig, policy: str, **extra: Any) -> dict[str, Any]:
    """Plans, executes and renders one sample (`replay_sample`): the video at `out`, its report
    beside it (.json, with `policy`, `extra` and the settings), each under a temporary name
    until both are complete. Returns the report."""
    plan, execution, out_report, model = replay_sample(mjcf, sample, actions, bins, dynamic,
                                                       motion_cfg)
    caption = f"{policy}, {out_report['mode']}: {outcome(out_report)}"
    report_path = Path(out).with_suffix(".json")
    with replace_when_done(out) as video, replace_when_done(report_path) as tmp:
        frames = render_video(model, execution, plan, _occupancy(sample, bins), video, render_cfg,
                              caption=caption)
        out_report.update(policy=policy, **extra, video=str(out), frames=frames,
                          render=to_dict(render_cfg), motion=to_dict(motion_cfg),
                          mujoco_gl=os.environ.get("MUJOCO_GL"), commit=git_commit())
        tmp.write_text(json.dumps(out_report, indent=2) + "\n")
    return out_report


def _occupancy(sample: dict[str, Any], bins: int) -> np.ndarray:
    """(bins, bins) uint8 occupancy of an `ArmDataset` item (tensors or arrays)."""
    return as_numpy(sample["occupancy"]).reshape(bins, bins).round().astype(np.uint8)


ActionsFn = Callable[[dict[str, Any]], Any]
_MAX_LISTED = 20  # failures listed by index in evaluate_executed's result


def evaluate_executed(data_path: str | Path, split: str, bins: int, count: int | None = None,
                      actions_fn: ActionsFn | None = None, run: Any = None, dynamic: bool = False,
                      config: MotionConfig = MotionConfig(), *, first: int = 0,
                      batch_size: int = 32, device: str = "cpu", progress: bool = False,
                      run_policy: str = "planner") -> dict[str, Any]:
    """Executed success (docs/spec.md §4) of a policy on `count` scenes (None: all; clamped to
    the split) of a split of the HDF5 dataset (docs/spec.md §6) from `first` on: `summarize`'s dict.

    The policy is actions_fn (a batch of stacked `ArmDataset` tensors -> (B, n, n) int actions),
    else the trained run (a run directory or a `runs.load_run` result, through
    `evaluation.predict_actions` with `run_policy`, one of `evaluation.POLICIES`), else the BFS
    expert on the true C-space. `dynamic`: mj_step and the position actuators. Raises DatasetError
    for a bad file or a scene whose stored data cannot be read (naming the index).
    """
    import torch  # local: only dataset evaluation needs torch
    from tqdm import tqdm

    from arm_idp import dataset

    data = dataset.ArmDataset(data_path, split, bins)
    # clamped to the split here; the CLIs (evaluate --executed, replay --count) refuse a larger N
    stop = len(data) if count is None else min(len(data), first + count)
    policy = "custom"
    if actions_fn is None and run is not None:
        from arm_idp import evaluation, runs  # local: trained runs pull in the planners

        run = runs.load_run(run, device) if isinstance(run, (str, Path)) else run
        actions_fn = lambda batch: evaluation.predict_actions(run, batch, run_policy)  # noqa: E731
        policy = "run" if run_policy == "planner" else f"run-{run_policy}"
    elif actions_fn is None:
        actions_fn, policy = (lambda b: expert_actions(as_numpy(b["opt_actions"]))), "expert"
    reports = []
    # One validated handle for the stored MJCF strings (the file's `mjcf`): dataset.read_scene
    # opens and checks the file per call (~25 ms), longer than a kinematic execution.
    with (dataset.open_checked(data_path) as f,
          tqdm(total=stop - first, unit="scene", disable=not show_progress(progress)) as bar):
        stored = f[split]["mjcf"].asstr()
        for lo in range(first, stop, batch_size):
            indices = range(lo, min(stop, lo + batch_size))
            scenes = [_read(data, stored, i, data_path, split) for i in indices]
            batch = {k: torch.stack([s[k] for s, _ in scenes]) for k in scenes[0][0]}
            with torch.no_grad():
                actions = as_numpy(actions_fn(batch))
            for b, (sample, mjcf) in enumerate(scenes):
                _, _, rep, _ = replay_sample(mjcf, sample, actions[b], bins, dynamic, config)
                reports.append(dict(rep, index=int(sample["index"])))
                bar.update(1)
    return summarize(reports, mode="dynamic" if dynamic else "kinematic", policy=policy)


def _read(data: Any, stored: Any, index: int, path: str | Path, split: str) -> tuple[Any, str]:
    """(ArmDataset item, MJCF) of one scene; a corrupt HDF5 chunk becomes a DatasetError naming
    the file, the split and the index (h5py raises a bare OSError such as "inflate() failed")."""
    from arm_idp import dataset

    try:
        return data[index], stored[index]
    except OSError as err:
        raise dataset.DatasetError(f"{path}: cannot read {split} scene {index}: "
                                   f"{str(err).splitlines()[0]}") from err


def summarize(reports: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    """Aggregates per-scene reports (from `report`) into rates and extremes. A failed execution
    counts once, in `contact` (the arm touched an obstacle; what a mapper's missed obstacle cells
    cause) or `missed_goal` (no contact, but the plan or the motion did not end at the goal), so
    contact + missed_goal = 1 − executed_success."""
    n = len(reports)
    if n == 0:
        return dict(n=0, **extra)
    share = lambda key: float(np.mean([bool(r[key]) for r in reports]))  # noqa: E731
    touched = [r["contacts"] > 0 for r in reports]
    ratios = [r["path_length"] / r["optimal_length"] for r in reports
              if r["plan_reached_goal"] and r["optimal_length"]]
    clear = [r["min_clearance"] for r in reports if r["contacts"] == 0]
    track = [r["tracking_error_max"] for r in reports]
    failures = [{"index": r.get("index"), "status": r["status"], "contacts": r["contacts"]}
                for r in reports if not r["success"]]
    return dict(n=n, executed_success=share("success"), plan_success=share("plan_reached_goal"),
                reached=share("reached"), contact=float(np.mean(touched)),
                missed_goal=float(np.mean([not r["success"] and not t
                                           for r, t in zip(reports, touched)])),
                mean_path_ratio=float(np.mean(ratios)) if ratios else None,
                tracking_error_max=float(np.max(track)), tracking_error_mean=float(np.mean(track)),
                unstable=float(np.mean([r.get("sim_warnings", 0) > 0 for r in reports])),
                min_clearance=float(np.min(clear)) if clear else None, n_failures=len(failures),
                failures=failures[:_MAX_LISTED], **extra)


_OUTCOMES = {"blocked": "failed: the policy moves into an obstacle cell",
             "loop": "failed: the policy loops (revisits a cell)",
             "max_steps": "failed: the policy wanders past the step limit"}
_CONTACT_UNIT = {"kinematic": "samples", "dynamic": "physics steps"}


def outcome(report: dict[str, Any]) -> str:
    """A plain-words outcome of a replay report ("reached the goal without contact", ...)."""
    if report["status"] != "reached":
        return _OUTCOMES.get(report["status"], f"failed: {report['status']}")
    contact = ("without contact" if report["contacts"] == 0 else
               f"with contact ({report['contacts']} {_CONTACT_UNIT[report['mode']]})")
    if report["reached"]:
        return f"reached the goal {contact}"
    return f"plan reaches the goal, the arm stops {report['final_error']:.3f} rad off, {contact}"


def report_line(report: dict[str, Any], clearance_max: float) -> str:
    """One line of a replay report: outcome, status, contacts, clearance, path, tracking."""
    clearance = report["min_clearance"]
    # clearance is measured up to clearance_max (mj_geomDistance's distmax): the cap is a bound
    shown = f"≥ {clearance_max:g}" if clearance >= clearance_max else f"{clearance:.4f}"
    return (f"{report['policy']}: {outcome(report)}; status {report['status']}, reached "
            f"{report['reached']}, success {report['success']}, contacts {report['contacts']}, "
            f"min clearance {shown} m, path {report['path_length']} vs optimal "
            f"{report['optimal_length']}, tracking error {report['tracking_error_max']:.4f} rad")


def summary_line(summary: dict[str, Any], split: str) -> str:
    """One line of an `evaluate_executed` summary, in % (the JSON keeps fractions)."""
    return (f"executed success {100 * summary['executed_success']:.1f} % over {summary['n']} "
            f"{split} scenes ({summary['mode']}; plan success "
            f"{100 * summary['plan_success']:.1f} %; failed with contact "
            f"{100 * summary['contact']:.1f} %, missed the goal without contact "
            f"{100 * summary['missed_goal']:.1f} %; max tracking error "
            f"{summary['tracking_error_max']:.4f} rad)")
