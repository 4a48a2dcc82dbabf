"""The loop of `python -m arm_idp.train`: one epoch of a stage (`train_epoch`: the mapper BCE, the
planner's action-set loss or both, plus the Jacobian penalty; docs/spec.md §7, §8), the epochs of a
run (validated, checkpointed: an epoch's metrics row and its checkpoints land together), and the
test of best.pt into test.json. `Diverged` (a non-finite loss or gradient, a diverging forward
solve) is a result: the best checkpoint is tested, flagged; `TrainingError` is a crash."""

from __future__ import annotations

import json
import math
import shlex
import shutil
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader, DistributedSampler, Subset

from arm_idp import evaluation, figures, runs
from arm_idp.config import (atomic_write_text, interrupts_deferred, raise_if_interrupted,
                            show_progress)
from arm_idp.evaluation import planner_input
from arm_idp.learn.config import (DIVERGE_RESIDUAL, DIVERGE_SHARE, EVAL_BATCH_SIZE, SCHEDULES,
                                  TrainConfig, mapper_kwargs, planner_kwargs)
from arm_idp.learn.dist import Dist, all_reduce, barrier, rng_state, seed_all, set_rng_state
from arm_idp.learn.report import epoch_summary, plan_text, stage_plan, unconverged_warning
from arm_idp.learn.rundir import atomic_figure, commit_staged, config_document, prepare_out
from arm_idp.nets.mapper import build_mapper
from arm_idp.nets.mapper.kinematic import SDF_REACH, signed_distance_loss
from arm_idp.nets.metrics import action_set_loss

class TrainingError(RuntimeError):
    """The run cannot go on (non-finite loss, diverging solve); the message names epoch and step."""


DIVERGED_EXIT = 3  # train's exit status when the run diverged (its test.json holds best.pt's)


class Diverged(TrainingError):
    """A non-finite loss, gradient or weight, or a forward solve that did not settle: a result
    of the run (its best checkpoint is tested, flagged diverged, as the paper counts them)."""


def make_optimizer(cfg: TrainConfig, params: list[nn.Parameter]) -> torch.optim.Optimizer:
    """cfg.optimizer (RMSprop or Adam) at cfg.lr over `params`."""
    opt_cls = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}[cfg.optimizer]
    return opt_cls(params, lr=cfg.lr)


def train_epoch(cfg: TrainConfig, stage: str, epoch: int, step: int, planner: nn.Module,
                mapper: nn.Module | None, loader: DataLoader, optimizer: torch.optim.Optimizer,
                d: Dist, total: int, progress: bool = True, where: dict[str, int] | None = None,
                ) -> tuple[dict[str, float], int]:
    """One epoch of `stage`: (per-step means over every rank, the step count after it).
    `progress` shows a bar on rank 0; `where`, when given, is kept at {"epoch", "step"} of the
    step in progress (1-based epoch), so that an interrupt can say where it stopped."""
    from tqdm import tqdm

    device, jac_weight = d.device, cfg.penalty * cfg.phase(epoch)[1]
    for m in (planner, mapper):
        if m is not None:
            m.train()
    sums: Counter[str] = Counter()
    counts: Counter[str] = Counter()  # unconverged samples (summed, not averaged per step)
    n_steps = 0
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{total} [{stage}]", leave=False,
               disable=not (d.main and show_progress(progress)), dynamic_ncols=True)
    first, count = cfg.stage_span(stage)
    for i, batch in enumerate(bar):
        raise_if_interrupted()
        # each step's rate from its place in its stage, so a resumed run follows the same curve
        lr = cfg.stage_lr(stage, ((epoch - first) * len(loader) + i) / (count * len(loader)),
                          epoch)
        for group in optimizer.param_groups:
            group["lr"] = lr
        b, step = {k: v.to(device) for k, v in batch.items()}, step + 1
        if where is not None:
            where.update(epoch=epoch + 1, step=step)
        at = f"epoch {epoch + 1} step {step}"
        try:
            loss, parts, info = _step_loss(cfg, stage, jac_weight, planner, mapper, b)
        except (RuntimeError, ValueError, FloatingPointError) as e:
            # a solver's non-finite residual is divergence; anything else is a crash
            error = Diverged if isinstance(e, FloatingPointError) else TrainingError
            raise error(f"forward failed at {at}: {type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''}") from e
        bad_loss, bad_res, unsettled = all_reduce(
            [float(not math.isfinite(float(loss.detach()))), *_divergence(cfg, info)], d,
            dist.ReduceOp.MAX if d.world > 1 else None)
        if bad_loss:
            raise Diverged(f"non-finite loss at {at} (stage {stage}); stopped, last good "
                           "checkpoint kept")
        if bad_res:
            raise Diverged(f"forward solve diverged at {at}: {unsettled:.0%} of the batch ended "
                           f"with relative residual > {DIVERGE_RESIDUAL} (more than "
                           f"{DIVERGE_SHARE:.0%} of a batch did not settle; lower --lr or "
                           "--train-opt clip)")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.clip if cfg.clip else float("inf")))
        if not math.isfinite(norm):
            raise Diverged(f"non-finite gradient at {at} (stage {stage}); stopped, last good "
                           "checkpoint kept")
        optimizer.step()
        n_steps += 1
        vals = {"loss": float(loss.detach()), "grad_norm": norm,
                **{k: float(v.detach()) for k, v in parts.items()},
                **{k: float(info[k].detach().float().mean()) for k in
                   ("fwd_iters", "fwd_residual", "bwd_iters", "bwd_residual") if k in info}}
        sums.update(vals)
        counts.update(_unconverged_counts(info))  # read after backward filled bwd_*
        bar.set_postfix(loss=f"{vals['loss']:.4f}")
    bar.close()
    keys, count_keys = sorted(sums), sorted(counts)
    reduced = all_reduce([sums[k] for k in keys] + [counts[k] for k in count_keys]
                         + [float(n_steps)], d)
    steps = max(reduced[-1], 1.0)
    stats = {k: v / steps for k, v in zip(keys, reduced[: len(keys)])}
    total_counts = dict(zip(count_keys, reduced[len(keys) : -1]))
    if total_counts.get("samples"):  # shares over every sample of the epoch, all ranks
        stats.update({k: total_counts[k] / total_counts["samples"]
                      for k in ("unconverged", "fwd_unconverged", "bwd_unconverged")})
    stats["steps"] = float(n_steps)
    return stats, step


def _step_loss(cfg: TrainConfig, stage: str, jac_weight: float, planner: nn.Module,
               mapper: nn.Module | None, b: dict[str, Tensor]
               ) -> tuple[Tensor, dict[str, Tensor], dict[str, Any]]:
    """(loss, its logged parts, the planner's solver info) of one batch `b` in `stage`: the
    mapper's BCE (+ sdf_weight x its sub-pixel loss), or the planner's loss on what it sees
    (+ the mapper's BCE in the joint stage, λ 1; + jac_weight x the Jacobian penalty)."""
    parts: dict[str, Tensor] = {}
    if stage == "mapper":
        if cfg.sdf_weight > 0:
            m_logits, aux = mapper(b["workspace"], with_aux=True)
            parts["mapper_sdf"] = signed_distance_loss(aux["signed"], b["sdf"])
        else:
            m_logits = mapper(b["workspace"])
        parts["mapper_bce"] = F.binary_cross_entropy_with_logits(m_logits, b["occupancy"])
        return parts["mapper_bce"] + cfg.sdf_weight * parts.get("mapper_sdf", 0.0), parts, {}
    # what the planner sees: the one function evaluation and prediction use too
    occ_in, m_logits = planner_input(mapper if stage == "joint" else None, b)
    if m_logits is not None:
        parts["mapper_bce"] = F.binary_cross_entropy_with_logits(m_logits, b["occupancy"])
    logits, info = planner(occ_in, b["goal_map"])
    parts["planner_loss"] = action_set_loss(logits, b["opt_actions"], b["dist"])
    loss = parts["planner_loss"] + parts.get("mapper_bce", 0.0)
    if jac_weight > 0:
        parts["jac_penalty"] = info["jac_penalty"].mean()
        loss = loss + jac_weight * parts["jac_penalty"]
    return loss, parts, info


def _divergence(cfg: TrainConfig, info: dict[str, Any]) -> tuple[float, float]:
    """(1.0 if the forward solve diverged else 0.0, share of the batch that did not settle).
    A failing implicit planner's bounded state (ConvGPPN's GRU: [-1, 1]) does not blow up but
    wanders, its last step still large where a slow healthy solve ends small (0.02 in `make demo`):
    a sample has not settled when it missed its tolerance with a final relative residual above
    DIVERGE_RESIDUAL, the solve diverged when more than DIVERGE_SHARE of the batch has not.
    Unrolled planners need no fixed point; a non-finite residual of any planner is divergence."""
    residual = info.get("fwd_residual")
    if residual is None:
        return 0.0, 0.0
    residual = residual.detach()
    if not bool(torch.isfinite(residual).all()):
        return 1.0, 1.0
    if "fwd_converged" not in info:  # ADP
        return 0.0, 0.0
    unsettled = (residual > DIVERGE_RESIDUAL) & ~info["fwd_converged"].detach()
    share = float(unsettled.float().mean())
    return float(share > DIVERGE_SHARE), share


def _unconverged_counts(info: dict[str, Any]) -> dict[str, float]:
    """Samples of an implicit step whose forward or backward solve missed its tolerance (their
    implicit gradient, exact only at a fixed point, was taken away from one); empty for ADP."""
    if "fwd_converged" not in info:
        return {}
    fwd, bwd = info["fwd_converged"].detach(), info["bwd_converged"].detach()
    return {"samples": float(fwd.numel()), "fwd_unconverged": float((~fwd).sum()),
            "bwd_unconverged": float((~bwd).sum()), "unconverged": float((~(fwd & bwd)).sum())}


def train(cfg: TrainConfig, out: Path, mode: str, d: Dist, argv: list[str], *,
          progress: bool = True, where: dict[str, int] | None = None) -> None:
    """The training loop. `where` ({"epoch", "step", "saved"}) is kept at the step in progress
    and the epoch last.pt holds, for the line an interrupt prints."""
    where = where if where is not None else {"epoch": 0, "step": 0, "saved": 0}
    seed_all(cfg.seed)
    run_dir, staged, fresh = prepare_out(out, mode) if d.main else (out, False, False)
    barrier(d)
    try:
        _train(cfg, out, run_dir, staged, mode, d, argv, progress, where)
    except Diverged as e:  # a result, not a crash: its best checkpoint is tested, flagged
        if d.main and where["saved"] and (out / "best.pt").is_file():
            _finish(cfg, out, d.device, epochs_done=where["saved"], diverged=str(e))
        raise
    finally:
        if d.main and fresh and not where["saved"]:  # stopped before its first checkpoint
            shutil.rmtree(run_dir, ignore_errors=True)


def _train(cfg: TrainConfig, out: Path, run_dir: Path, staged: bool, mode: str, d: Dist,
           argv: list[str], progress: bool, where: dict[str, int]) -> None:
    device = d.device
    train_set, val_set, sampler, loaders, attrs = _data(cfg, d)
    planner, mapper = _modules(cfg, attrs, device)
    params = list(planner.parameters()) + (list(mapper.parameters()) if mapper is not None else [])
    optimizer = make_optimizer(cfg, params)
    config_doc = config_document(cfg, planner, mapper, attrs, d, argv)
    start_epoch, step, best_val, best_epoch = 0, 0, -math.inf, 0
    if mode == "resume":
        start_epoch, step, best_val, best_epoch = _resume(out, planner, mapper, optimizer,
                                                          config_doc, argv, d)
        where["saved"] = start_epoch
    if d.main:
        atomic_write_text(json.dumps(config_doc, indent=2, sort_keys=True) + "\n",
                          run_dir / runs.CONFIG_FILE)
        command = shlex.join(["python", "-m", "arm_idp.train", *argv]) + "\n"
        old = (run_dir / "argv.txt").read_text() if mode == "resume" else ""
        atomic_write_text(old + command, run_dir / "argv.txt")  # append-only on resume
    ids = [device.index] if device.type == "cuda" else None
    ddp_planner, ddp_mapper = (m if m is None or d.world == 1 else
                               nn.parallel.DistributedDataParallel(m, device_ids=ids)
                               for m in (planner, mapper))

    total = cfg.total_epochs
    base_k = planner.config["k"]  # --schedule's K factors multiply the K the planner was built with
    plan = stage_plan(cfg, base_k, len(train_set), len(val_set))
    if d.main and start_epoch == 0:
        print(plan_text(cfg, plan), flush=True)
    guess = [seconds / epochs for _, epochs, seconds in plan for _ in range(epochs)]  # by epoch
    took: list[float] = []  # measured seconds of the epochs this process ran
    for epoch in range(start_epoch, total):
        stage = cfg.stage(epoch)
        *_, k_factor, pool = cfg.phase(epoch)
        planner.set_k(base_k * k_factor)
        loader, val_loader = loaders[pool]
        sampler.set_epoch(epoch)
        t0 = time.perf_counter()
        stats, step = train_epoch(cfg, stage, epoch, step, ddp_planner, ddp_mapper, loader,
                                  optimizer, d, total, progress=progress, where=where)
        row: dict[str, Any] = {  # lr: the epoch's last step's; pooled: a coarse phase
            "epoch": epoch + 1, "stage": stage, "step": step, "lr": optimizer.param_groups[0]["lr"],
            "k": planner.config["k"], "bins": cfg.bins // pool, "pooled": pool > 1,
            "train/seconds": time.perf_counter() - t0, "train/peak_mb": _peak_mb(device),
            **{f"train/{k}": evaluation.finite_or_none(v) for k, v in stats.items()},
        }
        rng = rng_state()  # state at the end of the epoch, before evaluation touches anything
        if d.main:
            if not runs.all_finite(planner, mapper):
                raise Diverged(f"non-finite weights after epoch {epoch + 1} (step {step}); no "
                               "checkpoint written")
            val = _validate(cfg, stage, epoch, planner, mapper, val_loader, row)
            improved = cfg.chooses_best(epoch) and val["success"] > best_val
            if improved:
                best_val, best_epoch = val["success"], epoch + 1
            # none before the schedule's last phase (a phase best.pt never comes from)
            row["best/val_success"], row["best/epoch"] = (
                (best_val, best_epoch) if best_epoch else (None, None))
            ck = runs.make_checkpoint(planner, mapper, optimizer, epoch=epoch + 1, step=step,
                                      best_val=best_val, best_epoch=best_epoch,
                                      config=config_doc["train"], rng=rng)
            with interrupts_deferred():  # the epoch's row and its checkpoints, or neither
                runs.append_metrics(run_dir, row)
                if improved:
                    runs.save_checkpoint(ck, run_dir / "best.pt")
                runs.save_checkpoint(ck, run_dir / "last.pt")
                if staged and not where["saved"]:  # the new run has a checkpoint: replace the old
                    commit_staged(run_dir, out)
                    run_dir = out
                where["saved"] = epoch + 1
            took.append(time.perf_counter() - t0)  # the estimate, scaled to this machine
            eta = sum(took) / max(sum(guess[start_epoch: epoch + 1]), 1e-9) * sum(guess[epoch + 1:])
            print(epoch_summary(row, total, cspace_of_workspace=mapper is not None
                                and stage == "planner") + f", eta {eta / 60:.0f} min", flush=True)
        barrier(d)
        set_rng_state(rng)

    if d.main:  # test metrics of the best checkpoint, figures
        _finish(cfg, out, device, epochs_done=total)
    barrier(d)


def _validate(cfg: TrainConfig, stage: str, epoch: int, planner: nn.Module,
              mapper: nn.Module | None, loader: DataLoader, row: dict[str, Any]
              ) -> dict[str, float]:
    """The epoch's validation (every epoch validates: best.pt, the epoch line), added to `row`
    as val/*; the planner stage's last epoch warns when too few samples settled."""
    t1 = time.perf_counter()
    # a workspace run's planner stage is measured on the true C-space (its mapper is not
    # trained yet), its later stages on the mapper's maps, also by BFS on them
    workspace = mapper is not None and stage != "planner"
    device = next(planner.parameters()).device
    val = evaluation.evaluate_loader(planner, mapper if workspace else None, loader, device,
                                     oracle=workspace)
    if workspace:
        val["bfs_success"] = evaluation.evaluate_loader(planner, mapper, loader, device,
                                                        policy="bfs")["success"]
    row["val/seconds"] = time.perf_counter() - t1
    row.update({f"val/{k}": evaluation.finite_or_none(v) for k, v in val.items()})
    if stage == "planner" and epoch + 1 == sum(cfg.stage_span("planner")):
        warning = unconverged_warning(val, cfg, planner.config["k"])
        if warning:
            print(warning, file=sys.stderr, flush=True)
    return val


def _data(cfg: TrainConfig, d: Dist) -> tuple[Any, Any, DistributedSampler, dict, dict]:
    """(train set, val set, the train sampler, {pooling: (train loader, val loader)}, the data
    file's attributes): --train-limit / val_limit first, then tiling or upsampling, and for
    --schedule coarse-to-fine the grids pooled to half the bins too."""
    from arm_idp.dataset import ArmDataset, CoarserGrids, LongerPaths

    with_image = cfg.mapper is not None
    train_ds = ArmDataset(cfg.data, "train", cfg.bins, with_image=with_image,
                          sdf_cap=SDF_REACH if cfg.sdf_weight > 0 else None)
    val_ds = ArmDataset(cfg.data, "val", cfg.bins, with_image=with_image)
    train_set, val_set = (ds if limit is None else Subset(ds, range(min(limit, len(ds))))
                          for ds, limit in ((train_ds, cfg.train_limit), (val_ds, cfg.val_limit)))
    if (cfg.tile, cfg.upsample) != (1, 1):
        train_set, val_set = (LongerPaths(s, cfg.tile, cfg.upsample) for s in (train_set, val_set))
    sampler = DistributedSampler(train_set, num_replicas=d.world, rank=d.rank, shuffle=True,
                                 seed=cfg.seed)  # epoch seed = (seed, epoch) through set_epoch
    loaders = {}
    for pool in {p[4] for p in SCHEDULES[cfg.planner_schedule]} | {1}:
        sets = [s if pool == 1 else CoarserGrids(s, pool) for s in (train_set, val_set)]
        loaders[pool] = (DataLoader(sets[0], batch_size=cfg.batch_size, sampler=sampler,
                                    num_workers=cfg.workers),
                         DataLoader(sets[1], batch_size=EVAL_BATCH_SIZE, num_workers=cfg.workers))
    return train_set, val_set, sampler, loaders, train_ds.attrs


def _modules(cfg: TrainConfig, attrs: dict[str, Any], device: torch.device
             ) -> tuple[nn.Module, nn.Module | None]:
    """The planner (from --init-planner's weights, or fresh) and the mapper (from
    --init-mapper's, fresh, or none) on `device`; `resolve` checked that they build."""
    from arm_idp.nets.planners import build_planner

    if cfg.init_planner is not None:
        init = runs.read_checkpoint(Path(cfg.init_planner) / "best.pt")
        planner = runs.build_planner_from(init, bins=cfg.bins, name=cfg.planner,
                                          **planner_kwargs(cfg))
    else:
        planner = build_planner(cfg.planner, cfg.bins, **planner_kwargs(cfg))
    mapper = None
    if cfg.init_mapper is not None:  # its weights and config
        mapper = runs.build_mapper_from(runs.read_checkpoint(Path(cfg.init_mapper) / "best.pt"))
    elif cfg.mapper:
        mapper = build_mapper(name=cfg.mapper, bins=cfg.bins, **mapper_kwargs(cfg, attrs))
    return planner.to(device), None if mapper is None else mapper.to(device)


def _resume(out: Path, planner: nn.Module, mapper: nn.Module | None, optimizer: Any,
            config_doc: dict[str, Any], argv: list[str], d: Dist) -> tuple[int, int, float, int]:
    """Loads last.pt into the modules, the optimizer and every RNG, notes the resume in
    `config_doc`, drops metrics lines past it; (epoch, step, best val success, best epoch)."""
    # read on the CPU: load_state_dict copies onto each module's (and the optimizer's
    # parameters') device, and the RNG states must stay CPU ByteTensors
    ck = runs.read_checkpoint(out / "last.pt")
    planner.load_state_dict(ck["planner"])
    if mapper is not None:
        mapper.load_state_dict(ck["mapper"])
    optimizer.load_state_dict(ck["optimizer"])
    set_rng_state(ck["rng"])
    old_doc = json.loads((out / runs.CONFIG_FILE).read_text())
    config_doc["resumed_at_epochs"] = old_doc.get("resumed_at_epochs", []) + [ck["epoch"]]
    # the command that made the run stays its argv; each resume's is added to the list
    config_doc["argv"] = old_doc.get("argv", config_doc["argv"])
    config_doc["resume_argvs"] = old_doc.get("resume_argvs", []) + [list(argv)]
    if d.main:  # lines past the checkpoint (a crash between the two writes) are dropped
        kept = [r for r in runs.read_metrics(out) if r["epoch"] <= ck["epoch"]]
        atomic_write_text("".join(json.dumps(r) + "\n" for r in kept), out / runs.METRICS_FILE)
    return ck["epoch"], ck["step"], ck["best_val"], ck["best_epoch"]


def _peak_mb(device: torch.device) -> float:
    """Peak memory of this process so far, MB: CUDA allocations on a GPU, else the peak resident
    set (what a second run beside it must leave room for; torch itself is ~0.3 GB of it)."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 1e6
    import resource  # local: POSIX only

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return peak * (1 if sys.platform == "darwin" else 1024) / 1e6


def _finish(cfg: TrainConfig, out: Path, device: torch.device, epochs_done: int,
            diverged: str | None = None) -> None:
    """test.json (the test metrics of best.pt, with `epochs_done`, and `diverged` when the run
    stopped diverging: `runs.current_test`), curves.png and scenes.png."""
    from arm_idp.dataset import ArmDataset

    run = runs.load_run(out, device, "best")
    test_ds = ArmDataset(cfg.data, "test", cfg.bins, with_image=cfg.mapper is not None or None)
    loader = DataLoader(test_ds, batch_size=EVAL_BATCH_SIZE, num_workers=cfg.workers)
    t0 = time.perf_counter()
    metrics = evaluation.evaluate_loader(run.planner, run.mapper, loader, device,
                                         oracle=run.mapper is not None)
    doc = evaluation.document(
        run, metrics, data=cfg.data, split="test", samples=len(test_ds),
        seconds=time.perf_counter() - t0, val_success=run.checkpoint["best_val"],
        epochs_done=epochs_done,  # last.pt's epoch: an extended run's old test is not current
        **({"diverged": diverged} if diverged else {}),
    )
    atomic_write_text(json.dumps(doc, indent=2) + "\n", out / "test.json")
    line = f"test ({len(test_ds)} scenes, best epoch {doc['epoch']}): {evaluation.result_text(doc)}"
    print(line, flush=True)
    atomic_figure(figures.plot_curves, out / "curves.png", runs.read_metrics(out))
    if cfg.figure_scenes:
        scenes = range(min(cfg.figure_scenes, len(test_ds)))
        atomic_figure(figures.plot_scenes, out / "scenes.png", run, test_ds, scenes)
