"""Fixed-point solvers behind one signature: plain (damped) iteration and Anderson acceleration.

Every solver takes a plain `f(z) -> z` on a batched tensor `z0` of shape (B, ...) and returns
`(z, SolverInfo)`. Options are keyword-only, so a typo is a `TypeError` (no `**kwargs`).

Convergence is measured per sample with the relative residual
``||f(z) - z||_2 / (||f(z)||_2 + eps)`` over all non-batch entries. The per-sample iteration count
(first iteration whose residual fell below `tol`) is tracked on the device with `torch.where`, so
the loop itself never waits on the host. Only every `check_every` iterations does the loop read one
boolean back (all samples converged? anything non-finite?), which on a GPU costs one synchronisation
per `check_every` steps and on a CPU is free; `check_every=0` never checks inside the loop (always
`max_iter` iterations) and reads the result once at the end. Samples that have converged keep
iterating until the whole batch has (or `max_iter` is reached): each extra step only moves them
closer to the fixed point, and it keeps the batch on one code path.

The returned `z` is `f(z_K)` for the last iterate `z_K`, and `residual` is that iterate's residual
``||f(z_K) - z_K|| / ||f(z_K)||``; with damping 1, `f(z_K)` is simply the next iterate.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

_EPS = 1e-12  # guards the relative residual of an all-zero f(z)


class SolverDivergedError(FloatingPointError):
    """A solver met a non-finite residual (NaN or inf); the message names solver and iteration."""


@dataclass
class SolverInfo:
    """Per-sample statistics of one solve.

    Attributes:
        iterations: (B,) int64, evaluations of f until the residual first fell below tol
            (the number performed when it never did).
        residual: (B,) float, relative residual of the last iterate.
        converged: (B,) bool, residual below tol at some iteration.
    """

    iterations: Tensor
    residual: Tensor
    converged: Tensor


SolverFn = Callable[..., "tuple[Tensor, SolverInfo]"]


def _residual(fz: Tensor, z: Tensor) -> Tensor:
    """Relative residual per sample: (B,) = ||fz - z|| / (||fz|| + eps) over non-batch dims."""
    batch = fz.shape[0]
    diff = (fz - z).reshape(batch, -1).norm(dim=1)
    return diff / (fz.reshape(batch, -1).norm(dim=1) + _EPS)


class _Tracker:
    """Device-side bookkeeping of per-sample convergence; reads the host only in `should_stop`."""

    def __init__(self, name: str, z0: Tensor, tol: float, check_every: int):
        batch = z0.shape[0]
        self.name, self.tol, self.check_every = name, tol, check_every
        self.iterations = torch.zeros(batch, dtype=torch.int64, device=z0.device)
        self.converged = torch.zeros(batch, dtype=torch.bool, device=z0.device)
        self.finite = torch.ones((), dtype=torch.bool, device=z0.device)
        self.residual = torch.full((batch,), float("inf"), dtype=z0.dtype, device=z0.device)

    def update(self, k: int, residual: Tensor) -> None:
        """Records iteration k's (1-based count of f evaluations) residual (B,)."""
        self.residual = residual
        self.finite = self.finite & torch.isfinite(residual).all()
        # iterations counts up while a sample is unconverged, then freezes
        self.iterations = torch.where(self.converged, self.iterations,
                                      torch.full_like(self.iterations, k))
        self.converged = self.converged | (residual < self.tol)

    def should_stop(self, k: int, max_iter: int) -> bool:
        """Checks (one host read) every check_every iterations and at the end; raises on NaN/inf."""
        last = k >= max_iter
        if not last and (self.check_every <= 0 or k % self.check_every != 0):
            return False
        if not bool(self.finite):
            raise SolverDivergedError(
                f"{self.name}: non-finite residual by iteration {k} of {max_iter} "
                f"(residual per sample: {self.residual.tolist()})")
        return last or bool(self.converged.all())

    def info(self) -> SolverInfo:
        return SolverInfo(self.iterations, self.residual, self.converged)


def _check_args(name: str, max_iter: int, damping: float) -> None:
    if max_iter < 1:
        raise ValueError(f"{name}: max_iter must be >= 1, got {max_iter}")
    if not 0.0 < damping <= 1.0:
        raise ValueError(f"{name}: damping must be in (0, 1], got {damping}")


def fixed_point(f: Callable[[Tensor], Tensor], z0: Tensor, *, max_iter: int, tol: float,
                damping: float = 1.0, check_every: int = 5) -> tuple[Tensor, SolverInfo]:
    """Damped fixed-point iteration z <- (1 - damping) z + damping f(z).

    Args:
        f: maps (B, ...) to (B, ...), same shape and dtype.
        z0: (B, ...) initial iterate.
        max_iter: at most this many evaluations of f.
        tol: per-sample relative residual tolerance (<= 0: always run max_iter).
        damping: β in (0, 1]; 1 is plain iteration.
        check_every: read convergence back to the host every this many iterations (0: never).

    Returns:
        (f(z_K) (B, ...), SolverInfo) for the last iterate z_K.

    Raises:
        SolverDivergedError: a residual was NaN or inf.
    """
    _check_args("fixed-point", max_iter, damping)
    tracker = _Tracker("fixed-point", z0, tol, check_every)
    z = z0
    for k in range(1, max_iter + 1):
        fz = f(z)
        tracker.update(k, _residual(fz, z))
        if tracker.should_stop(k, max_iter):
            break
        z = fz if damping == 1.0 else (1.0 - damping) * z + damping * fz
    return fz, tracker.info()


def anderson(f: Callable[[Tensor], Tensor], z0: Tensor, *, max_iter: int, tol: float,
             damping: float = 1.0, check_every: int = 5, m: int = 5,
             lam: float = 1e-4) -> tuple[Tensor, SolverInfo]:
    """Anderson acceleration (type II, Walker & Ni 2011; the DEQ implementation's form).

    Keeps the last m iterates X and images F = f(X); the next iterate mixes them with weights α
    that minimise ||Σ α_i (F_i - X_i)||² subject to Σ α_i = 1 (ridge λ on the Gram matrix):
    z <- damping Σ α_i F_i + (1 - damping) Σ α_i X_i. The weights are computed per sample from
    inner products over all of a sample's entries, so the step commutes with any permutation of
    those entries (a SymVIN's group action included). The ridge is relative: λ times the largest
    diagonal entry of GGᵀ (DEQ's absolute λ swamps the Gram matrix when the residuals are small,
    as a backward solve's are for a loss averaged over a batch, and Anderson degrades to averaging).

    Args:
        f, z0, max_iter, tol, damping, check_every: as in `fixed_point`.
        m: history length (>= 1).
        lam: ridge on the Gram matrix's diagonal, relative to its largest diagonal entry.

    Returns:
        (f(z_K) (B, ...), SolverInfo) for the last iterate z_K.

    Raises:
        SolverDivergedError: a residual was NaN or inf.
    """
    _check_args("anderson", max_iter, damping)
    if m < 1:
        raise ValueError(f"anderson: m must be >= 1, got {m}")
    tracker = _Tracker("anderson", z0, tol, check_every)
    shape, batch = z0.shape, z0.shape[0]
    x_hist = z0.new_zeros(batch, m, z0[0].numel())  # (B, m, d) iterates
    f_hist = torch.zeros_like(x_hist)                # (B, m, d) their images
    gram = z0.new_zeros(batch, m + 1, m + 1)         # bordered system [[0, 1ᵀ], [1, GGᵀ + λI]]
    gram[:, 0, 1:] = 1.0
    gram[:, 1:, 0] = 1.0
    rhs = z0.new_zeros(batch, m + 1, 1)
    rhs[:, 0] = 1.0
    eye = torch.eye(m, dtype=z0.dtype, device=z0.device)
    z = z0.reshape(batch, -1)
    for k in range(1, max_iter + 1):
        fz = f(z.reshape(shape)).reshape(batch, -1)
        tracker.update(k, _residual(fz, z))
        if tracker.should_stop(k, max_iter):
            break
        slot = (k - 1) % m
        x_hist[:, slot], f_hist[:, slot] = z, fz
        n = min(k, m)
        g = f_hist[:, :n] - x_hist[:, :n]                                   # (B, n, d)
        ggt = g @ g.transpose(1, 2)                                         # (B, n, n)
        scale = ggt.diagonal(dim1=1, dim2=2).amax(dim=1)[:, None, None] + _EPS
        gram[:, 1:n + 1, 1:n + 1] = ggt + lam * scale * eye[:n, :n]
        # solve_ex: no error check, hence no host sync on CUDA (the ridge keeps it regular)
        alpha = torch.linalg.solve_ex(gram[:, :n + 1, :n + 1], rhs[:, :n + 1])[0][:, 1:, 0]  # (B, n)
        mix_f = (alpha[:, None] @ f_hist[:, :n])[:, 0]                       # (B, d)
        if damping == 1.0:
            z = mix_f
        else:
            z = damping * mix_f + (1.0 - damping) * (alpha[:, None] @ x_hist[:, :n])[:, 0]
    return fz.reshape(shape), tracker.info()


SOLVERS: dict[str, SolverFn] = {"fixed-point": fixed_point, "anderson": anderson}


def get_solver(name: str) -> SolverFn:
    """Returns the solver registered under `name`; ValueError lists the valid names."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; choose from {sorted(SOLVERS)}")
    return SOLVERS[name]
