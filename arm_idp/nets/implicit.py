"""Implicit layer: no-grad fixed-point solve, one tracked step at z*, IFT backward by VJPs.

    z_star, fwd = solve(f, z0)                  # under no_grad: no graph, memory constant in K_fwd
    z_in = z_star.detach().requires_grad_()
    z_out = f(z_in)                             # the one tracked step (graph to θ and x)
    z = _IFTGrad.apply(z_out, z_in, ...)        # identity forward; backward below

Backward (Bai et al. 2019, DEQ; docs/spec.md §7): given g = ∂ℓ/∂z, solve the linear fixed point
w = (∂f/∂z)ᵀ w + g at z* with `get_solver(solver_bwd)` (at most K_bwd iterations), each iteration one
vector–Jacobian product through the tracked step, then hand w to that step, so autograd delivers
wᵀ ∂f/∂θ and wᵀ ∂f/∂x. `backward="one-step"` skips the solve (w = g: Jacobian-free
backpropagation, Fung et al. 2022, the one-step case of Geng et al. 2021's phantom gradient).

Per-sample stopping (`stop="sample"`, `arm_idp.nets.solvers`): given `restrict` (sample indices ->
f on those samples), both solves compute only the samples still iterating; the backward restricts
by building the tracked step anew on the samples left when some have stopped (one step's graph on
the survivors, against a VJP through the whole batch's at every later iteration).

Backward statistics: `implicit_solve` returns a `BackwardStats` whose (B,) tensors `iterations` and
`residual` are preallocated (-1 and NaN) and overwritten in place when autograd runs the backward,
so a caller reads them after `loss.backward()` from the same tensor objects it got at forward time.
"""
from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor

from arm_idp.nets.solvers import SOLVERS, Restrict, SolverInfo, Step, get_solver

BACKWARD_MODES = ("ift", "one-step")
_SOLVE_ARGS = ("f", "z0", "max_iter", "tol", "restrict")  # every solver's own arguments, not options


def solver_options(name: str | None = None) -> list[str]:
    """Returns the option names solver `name` takes, or (None) that some registered solver takes
    (damping, check_every, m, lam, stop)."""
    solvers = [get_solver(name)] if name is not None else list(SOLVERS.values())
    names = {key for solver in solvers for key in inspect.signature(solver).parameters}
    return sorted(names - set(_SOLVE_ARGS))


def check_options(options: Mapping[str, Any], name: str) -> None:
    """Raises ValueError, naming the solver and listing its valid names, for a key solver `name`
    does not take: a typo (`dampnig`) and another solver's option (Anderson's m for fixed-point)
    alike, since a silently dropped option is a setting the user believes in but never ran."""
    valid = solver_options(name)
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ValueError(f"solver {name!r} takes no option(s) {unknown}; choose from {valid}")


@dataclass
class BackwardStats:
    """Per-sample statistics of the backward solve, filled in place by autograd's backward.

    Attributes:
        iterations: (B,) int64; -1 until backward ran (0 for backward="one-step").
        residual: (B,) float; NaN until backward ran (and for "one-step", which solves nothing).
        converged: (B,) bool; False until backward ran, then whether the residual fell below
            tol_bwd (True for "one-step": it has no tolerance to miss).
    """

    iterations: Tensor
    residual: Tensor
    converged: Tensor

    @classmethod
    def empty(cls, z: Tensor) -> "BackwardStats":
        batch = z.shape[0]
        return cls(torch.full((batch,), -1, dtype=torch.int64, device=z.device),
                   torch.full((batch,), float("nan"), dtype=z.dtype, device=z.device),
                   torch.zeros((batch,), dtype=torch.bool, device=z.device))


@dataclass
class ImplicitResult:
    """What `implicit_solve` returns.

    Attributes:
        z: (B, ...) f(z*): the differentiable solution.
        fwd: SolverInfo of the forward solve.
        bwd: BackwardStats, filled in place when backward runs.
        z_in: the detached leaf z* the tracked step started from (None without a graph).
        z_out: f(z_in) before the IFT hook (None without a graph), for `jacobian_penalty`.
    """

    z: Tensor
    fwd: SolverInfo
    bwd: BackwardStats
    z_in: Tensor | None = None
    z_out: Tensor | None = None


def solver_call(name: str, f: Step, z0: Tensor, *, max_iter: int, tol: float,
                restrict: Restrict | None = None, **options: Any) -> tuple[Tensor, SolverInfo]:
    """Calls solver `name` with `options`, each of which it must take (`check_options`)."""
    solver = get_solver(name)
    check_options(options, name)
    return solver(f, z0, max_iter=max_iter, tol=tol, restrict=restrict, **options)


class _IFTGrad(torch.autograd.Function):
    """Identity on z_out = f(z_in); its backward solves w = (∂f/∂z)ᵀ w + g and returns w."""

    @staticmethod
    def forward(ctx, z_out: Tensor, z_in: Tensor, solve_bwd: Callable,
                restrict: Restrict | None, stats: BackwardStats):
        ctx.save_for_backward(z_out, z_in)
        ctx.solve_bwd, ctx.restrict, ctx.stats = solve_bwd, restrict, stats
        return z_out.clone()

    @staticmethod
    def backward(ctx, grad: Tensor):
        z_out, z_in = ctx.saved_tensors
        restrict = ctx.restrict

        def vjp_step(z_out: Tensor, z_in: Tensor, g: Tensor) -> Step:
            def step(w: Tensor) -> Tensor:  # w ↦ (∂f/∂z)ᵀ w + g, one VJP through a tracked step
                with torch.enable_grad():
                    (jtw,) = torch.autograd.grad(z_out, z_in, w, retain_graph=True)
                return jtw + g
            return step

        def vjp_rows(rows: Tensor) -> Step:  # the same on the samples `rows`, a graph of their own
            with torch.enable_grad():
                z_in_rows = z_in[rows].detach().requires_grad_()
                z_out_rows = restrict(rows)(z_in_rows)
            return vjp_step(z_out_rows, z_in_rows, grad[rows])

        w, info = ctx.solve_bwd(vjp_step(z_out, z_in, grad), torch.zeros_like(grad),
                                None if restrict is None else vjp_rows)
        ctx.stats.iterations.copy_(info.iterations)
        ctx.stats.residual.copy_(info.residual)
        ctx.stats.converged.copy_(info.converged)
        return w, None, None, None, None


def implicit_solve(f: Step, z0: Tensor, *, solver_fwd: str, solver_bwd: str,
                   max_iter: int, max_iter_bwd: int, tol: float, tol_bwd: float,
                   backward: str = "ift", options: Mapping[str, Any] | None = None,
                   options_bwd: Mapping[str, Any] | None = None,
                   restrict: Restrict | None = None) -> ImplicitResult:
    """Solves z* = f(z*) without a graph and makes z* differentiable by the IFT.

    Args:
        f: the weight-tied step (B, ...) -> (B, ...); may close over tensors that require grad.
        z0: (B, ...) initial state.
        solver_fwd, solver_bwd: names in `arm_idp.nets.solvers.SOLVERS`.
        max_iter, max_iter_bwd: K_fwd and K_bwd.
        tol, tol_bwd: per-sample relative residual tolerances of the two solves.
        backward: "ift" (solve the linear fixed point) or "one-step" (w = g).
        options, options_bwd: solver options of the forward and of the backward solve (each its
            own, as torchdeq's f_/b_ options; keys from `solver_options(solver)`, see `solver_call`).
        restrict: sample indices (A,) -> f on those samples alone (`arm_idp.nets.solvers`), so that
            a sample that stopped is no longer computed, forward and backward; None: f only.

    Returns:
        ImplicitResult; `z` is (B, ...) f(z*), differentiable w.r.t. whatever f closes over
        when grad is enabled.
    """
    if backward not in BACKWARD_MODES:
        raise ValueError(f"unknown backward mode {backward!r}; choose from {list(BACKWARD_MODES)}")
    options, options_bwd = dict(options or {}), dict(options_bwd or {})
    check_options(options, solver_fwd)  # both option sets fail here, before any solve
    check_options(options_bwd, solver_bwd)
    with torch.no_grad():
        z_star, fwd = solver_call(solver_fwd, f, z0, max_iter=max_iter, tol=tol,
                                  restrict=restrict, **options)
    bwd = BackwardStats.empty(z_star)
    if not torch.is_grad_enabled():
        return ImplicitResult(z_star, fwd, bwd)
    z_in = z_star.detach().requires_grad_()
    z_out = f(z_in)
    if not z_out.requires_grad:  # nothing upstream needs a gradient
        return ImplicitResult(z_out, fwd, bwd)
    if backward == "one-step":
        bwd.iterations.zero_()
        bwd.converged.fill_(True)
        return ImplicitResult(z_out, fwd, bwd, z_in, z_out)

    def solve_bwd(step: Step, w0: Tensor, rows: Restrict | None) -> tuple[Tensor, SolverInfo]:
        return solver_call(solver_bwd, step, w0, max_iter=max_iter_bwd, tol=tol_bwd,
                           restrict=rows, **options_bwd)

    z = _IFTGrad.apply(z_out, z_in, solve_bwd, restrict, bwd)
    return ImplicitResult(z, fwd, bwd, z_in, z_out)


def jacobian_penalty(z_out: Tensor, z_in: Tensor, *, samples: int = 1) -> Tensor:
    """Hutchinson estimate of ||∂f/∂z||_F² / dim per sample (Bai et al. 2021), differentiable.

    Args:
        z_out: (B, ...) f(z_in) with its graph (the tracked step).
        z_in: (B, ...) the leaf the step started from.
        samples: Gaussian probe vectors averaged.

    Returns:
        (B,) estimate; add `weight * penalty.mean()` to the loss.
    """
    batch = z_out.shape[0]
    total = z_out.new_zeros(batch)
    for _ in range(samples):
        eps = torch.randn_like(z_out)
        (vjp,) = torch.autograd.grad(z_out, z_in, eps, create_graph=True, retain_graph=True)
        total = total + vjp.reshape(batch, -1).pow(2).mean(dim=1)
    return total / samples
