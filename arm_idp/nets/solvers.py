"""Fixed-point solvers behind one signature: plain (damped) iteration and Anderson acceleration.

Every solver takes a plain `f(z) -> z` on a batched tensor `z0` of shape (B, ...) and returns
`(z, SolverInfo)`. Options are keyword-only, so a typo is a `TypeError` (no `**kwargs`).

Convergence is measured per sample with the relative residual
``||f(z) - z||_2 / (||f(z)||_2 + eps)`` over all non-batch entries. Each sample stops at the
first iteration whose residual falls below `tol` (`stop="sample"`, the default): its `f(z_k)`,
residual and count are kept from that iteration on, and it stops being computed at the next host
check. Computing only the samples still going needs `restrict`: given the indices (A,) of
the samples still iterating (into the batch of `z0`), it returns `f` on those samples alone,
(A, ...) -> (A, ...). Without it `f` runs on the whole batch, and the stopped samples' results
are still kept (the same results, no saving). `stop="batch"` is the older rule: every sample
iterates until all have met the tolerance (or `max_iter`), and each returns the batch's last
iterate. With `tol <= 0` no sample stops, so both rules run exactly `max_iter` iterations.

The loop never waits on the host between checks: the per-sample bookkeeping is `torch.where` on
the device. Only every `check_every` iterations does it read back (all samples converged?
anything non-finite? which samples stopped?), which on a GPU costs one synchronisation per
`check_every` steps and on a CPU is free; `check_every=0` never checks inside the loop (always
`max_iter` iterations, nothing dropped) and reads the result once at the end. A sample's result
does not depend on `check_every`, nor (for `stop="sample"`) on the other samples of its batch.

The returned `z` is `f(z_k)` for each sample's last iterate `z_k`, and `residual` is that
iterate's residual ``||f(z_k) - z_k|| / ||f(z_k)||``; with damping 1, `f(z_k)` is simply the next
iterate.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

_EPS = 1e-12  # guards the relative residual of an all-zero f(z)
STOPS = ("sample", "batch")

Step = Callable[[Tensor], Tensor]
Restrict = Callable[[Tensor], Step]  # indices (A,) into the batch -> f on those samples alone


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
        evaluations: evaluations of f summed over samples: the work the solve did (B·max_iter
            for `stop="batch"` at the cap; about the sum of `iterations` for `stop="sample"`).
    """

    iterations: Tensor
    residual: Tensor
    converged: Tensor
    evaluations: int = 0


SolverFn = Callable[..., "tuple[Tensor, SolverInfo]"]


def _residual(fz: Tensor, z: Tensor) -> Tensor:
    """Relative residual per sample: (B,) = ||fz - z|| / (||fz|| + eps) over non-batch dims."""
    batch = fz.shape[0]
    diff = (fz - z).reshape(batch, -1).norm(dim=1)
    return diff / (fz.reshape(batch, -1).norm(dim=1) + _EPS)


def _where(mask: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Per-sample choice: a where mask (B,) else b, for (B, ...) tensors."""
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


class _ActiveSet:
    """The samples of one solve still iterating, and the results of those that stopped.

    `f` is the step on the active samples; the solver calls `update` after each evaluation,
    `should_stop` (the host read), then `shrink`, which drops the samples that stopped and
    returns the positions (into the active set) of those that go on, for the solver to index its
    own state by. Device-side bookkeeping only, except at the checks.
    """

    def __init__(self, name: str, f: Step, z0: Tensor, *, tol: float, check_every: int,
                 stop: str, restrict: Restrict | None):
        if stop not in STOPS:
            raise ValueError(f"{name}: stop must be one of {list(STOPS)}, got {stop!r}")
        batch, device = z0.shape[0], z0.device
        self.name, self.tol, self.check_every = name, tol, check_every
        # with tol <= 0 no sample stops, so both rules are the batch rule (no bookkeeping)
        self.per_sample, self.restrict, self.f = stop == "sample" and tol > 0, restrict, f
        self.batch = batch
        self.rows: Tensor | None = None  # active samples' indices into the batch (None: all)
        self.evaluations, self._checked = 0, False
        # the active samples' bookkeeping ...
        self.iterations = torch.zeros(batch, dtype=torch.int64, device=device)
        self.converged = torch.zeros(batch, dtype=torch.bool, device=device)
        self.residual = torch.full((batch,), float("inf"), dtype=z0.dtype, device=device)
        self.kept: Tensor | None = None  # f(z_k) at each active sample's first converged k
        self.finite = torch.ones((), dtype=torch.bool, device=device)
        # ... and the batch's, filled as samples leave the active set
        self.out: Tensor | None = None
        self.out_info = SolverInfo(self.iterations.clone(), self.residual.clone(),
                                   self.converged.clone())

    def update(self, k: int, z: Tensor, fz: Tensor) -> None:
        """Records iteration k's (1-based count of f evaluations) image fz of the iterate z."""
        residual = _residual(fz, z)
        self.evaluations += fz.shape[0]
        self.finite = self.finite & torch.isfinite(residual).all()
        was = self.converged
        # iterations counts up while a sample is unconverged, then freezes
        self.iterations = torch.where(was, self.iterations, torch.full_like(self.iterations, k))
        self.converged = was | (residual < self.tol)
        if self.per_sample:  # a converged sample keeps its first converged image and residual
            self.residual = torch.where(was, self.residual, residual)
            self.kept = fz if self.kept is None else _where(was, self.kept, fz)
        else:
            self.residual = residual

    def should_stop(self, k: int, max_iter: int) -> bool:
        """Checks (one host read) every check_every iterations and at the end; raises on NaN/inf."""
        last = k >= max_iter
        self._checked = last or (self.check_every > 0 and k % self.check_every == 0)
        if not self._checked:
            return False
        if not bool(self.finite):
            raise SolverDivergedError(
                f"{self.name}: non-finite residual by iteration {k} of {max_iter} "
                f"(residual per sample: {self.residual.tolist()})")
        return last or bool(self.converged.all())

    def shrink(self) -> Tensor | None:
        """After a check: drops the stopped samples from the active set and returns the positions
        (A',) of the others in it; None when nothing is dropped (no check, no `restrict`, batch
        rule, or none stopped)."""
        if not (self._checked and self.per_sample and self.restrict is not None):
            return None
        going = ~self.converged
        keep = going.nonzero().squeeze(1)
        if keep.numel() == going.numel():
            return None
        self._store(self.converged, self.kept)
        rows = self.rows if self.rows is not None else torch.arange(self.batch, device=keep.device)
        self.rows = rows[keep]
        self.iterations, self.residual = self.iterations[keep], self.residual[keep]
        self.converged, self.kept = self.converged[keep], self.kept[keep]
        self.f = self.restrict(self.rows)
        return keep

    def _store(self, mask: Tensor, z: Tensor) -> None:
        """Writes the active samples selected by mask (with their images z) into the batch's."""
        if self.out is None:
            self.out = z.new_empty(self.batch, *z.shape[1:])
        pos = mask.nonzero().squeeze(1)
        rows = pos if self.rows is None else self.rows[pos]
        self.out[rows] = z[pos]
        for key in ("iterations", "residual", "converged"):
            getattr(self.out_info, key)[rows] = getattr(self, key)[pos]

    def finish(self, fz: Tensor) -> tuple[Tensor, SolverInfo]:
        """The batch's results, given the active samples' last image fz."""
        z = _where(self.converged, self.kept, fz) if self.per_sample else fz
        if self.rows is None:  # nothing ever left: the active set is the batch
            return z, SolverInfo(self.iterations, self.residual, self.converged, self.evaluations)
        self._store(torch.ones_like(self.converged), z)
        self.out_info.evaluations = self.evaluations
        return self.out, self.out_info


def _check_args(name: str, max_iter: int, damping: float) -> None:
    if max_iter < 1:
        raise ValueError(f"{name}: max_iter must be >= 1, got {max_iter}")
    if not 0.0 < damping <= 1.0:
        raise ValueError(f"{name}: damping must be in (0, 1], got {damping}")


def fixed_point(f: Step, z0: Tensor, *, max_iter: int, tol: float, damping: float = 1.0,
                check_every: int = 5, stop: str = "sample",
                restrict: Restrict | None = None) -> tuple[Tensor, SolverInfo]:
    """Damped fixed-point iteration z <- (1 - damping) z + damping f(z).

    Args:
        f: maps (B, ...) to (B, ...), same shape and dtype.
        z0: (B, ...) initial iterate.
        max_iter: at most this many evaluations of f.
        tol: per-sample relative residual tolerance (<= 0: always run max_iter).
        damping: β in (0, 1]; 1 is plain iteration.
        check_every: read convergence back to the host every this many iterations (0: never).
        stop: "sample" (each sample stops at its tolerance) or "batch" (all once all have).
        restrict: indices (A,) -> f on those samples (see the module docstring); None: f only.

    Returns:
        (f(z_k) (B, ...), SolverInfo) for each sample's last iterate z_k.

    Raises:
        SolverDivergedError: a residual was NaN or inf.
    """
    _check_args("fixed-point", max_iter, damping)
    active = _ActiveSet("fixed-point", f, z0, tol=tol, check_every=check_every, stop=stop,
                        restrict=restrict)
    z = z0
    for k in range(1, max_iter + 1):
        fz = active.f(z)
        active.update(k, z, fz)
        if active.should_stop(k, max_iter):
            break
        keep = active.shrink()
        if keep is not None:
            z, fz = z[keep], fz[keep]
        z = fz if damping == 1.0 else (1.0 - damping) * z + damping * fz
    return active.finish(fz)


def anderson(f: Step, z0: Tensor, *, max_iter: int, tol: float, damping: float = 1.0,
             check_every: int = 5, m: int = 5, lam: float = 1e-4, stop: str = "sample",
             restrict: Restrict | None = None) -> tuple[Tensor, SolverInfo]:
    """Anderson acceleration (type II, Walker & Ni 2011; the DEQ implementation's form).

    Keeps the last m iterates X and images F = f(X); the next iterate mixes them with weights α
    that minimise ||Σ α_i (F_i - X_i)||² subject to Σ α_i = 1 (ridge λ on the Gram matrix):
    z <- damping Σ α_i F_i + (1 - damping) Σ α_i X_i. The weights are computed per sample from
    inner products over all of a sample's entries, so the step commutes with any permutation of
    those entries (a SymVIN's group action included). The ridge is relative: λ times the largest
    diagonal entry of GGᵀ (DEQ's absolute λ swamps the Gram matrix when the residuals are small,
    as a backward solve's are for a loss averaged over a batch, and Anderson degrades to averaging).

    Args:
        f, z0, max_iter, tol, damping, check_every, stop, restrict: as in `fixed_point`.
        m: history length (>= 1).
        lam: ridge on the Gram matrix's diagonal, relative to its largest diagonal entry.

    Returns:
        (f(z_k) (B, ...), SolverInfo) for each sample's last iterate z_k.

    Raises:
        SolverDivergedError: a residual was NaN or inf.
    """
    _check_args("anderson", max_iter, damping)
    if m < 1:
        raise ValueError(f"anderson: m must be >= 1, got {m}")
    shape, batch = z0.shape, z0.shape[0]

    def flat(step: Step) -> Step:  # the solve runs on (A, d); f on (A, ...)
        return lambda z: step(z.reshape(-1, *shape[1:])).reshape(z.shape[0], -1)

    active = _ActiveSet("anderson", flat(f), z0.reshape(batch, -1), tol=tol,
                        check_every=check_every, stop=stop,
                        restrict=None if restrict is None else (lambda rows: flat(restrict(rows))))
    x_hist = z0.new_zeros(batch, m, z0[0].numel())  # (A, m, d) iterates
    f_hist = torch.zeros_like(x_hist)                # (A, m, d) their images
    gram = z0.new_zeros(batch, m + 1, m + 1)         # bordered system [[0, 1ᵀ], [1, GGᵀ + λI]]
    gram[:, 0, 1:] = 1.0
    gram[:, 1:, 0] = 1.0
    rhs = z0.new_zeros(batch, m + 1, 1)
    rhs[:, 0] = 1.0
    eye = torch.eye(m, dtype=z0.dtype, device=z0.device)
    z = z0.reshape(batch, -1)
    for k in range(1, max_iter + 1):
        fz = active.f(z)
        active.update(k, z, fz)
        if active.should_stop(k, max_iter):
            break
        keep = active.shrink()
        if keep is not None:
            z, fz, x_hist, f_hist = z[keep], fz[keep], x_hist[keep], f_hist[keep]
            gram, rhs = gram[keep], rhs[keep]
        slot = (k - 1) % m
        x_hist[:, slot], f_hist[:, slot] = z, fz
        n = min(k, m)
        g = f_hist[:, :n] - x_hist[:, :n]                                   # (A, n, d)
        ggt = g @ g.transpose(1, 2)                                         # (A, n, n)
        scale = ggt.diagonal(dim1=1, dim2=2).amax(dim=1)[:, None, None] + _EPS
        gram[:, 1:n + 1, 1:n + 1] = ggt + lam * scale * eye[:n, :n]
        # solve_ex: no error check, hence no host sync on CUDA (the ridge keeps it regular)
        alpha = torch.linalg.solve_ex(gram[:, :n + 1, :n + 1], rhs[:, :n + 1])[0][:, 1:, 0]  # (A, n)
        mix_f = (alpha[:, None] @ f_hist[:, :n])[:, 0]                       # (A, d)
        if damping == 1.0:
            z = mix_f
        else:
            z = damping * mix_f + (1.0 - damping) * (alpha[:, None] @ x_hist[:, :n])[:, 0]
    z, info = active.finish(fz)
    return z.reshape(shape), info


SOLVERS: dict[str, SolverFn] = {"fixed-point": fixed_point, "anderson": anderson}


def get_solver(name: str) -> SolverFn:
    """Returns the solver registered under `name`; ValueError lists the valid names."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; choose from {sorted(SOLVERS)}")
    return SOLVERS[name]
