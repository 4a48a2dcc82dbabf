"""Implicit layer: IFT gradient = unrolled gradient = finite differences; stats; memory; penalty."""
import re

import pytest
import torch

from arm_idp.nets import implicit
from arm_idp.nets.implicit import implicit_solve, jacobian_penalty, solver_call, solver_options
from arm_idp.nets.solvers import SOLVERS

_DIM = 8
_TIGHT = {"max_iter": 400, "max_iter_bwd": 400, "tol": 1e-13, "tol_bwd": 1e-13}


def _options(solver: str) -> dict:
    """Tight options of `solver`: only those it takes (another solver's is an error)."""
    return {"check_every": 1, **({"lam": 1e-10} if solver == "anderson" else {})}


def _problem(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(_DIM, _DIM, generator=gen, dtype=torch.float64)
    a = (0.6 * a / torch.linalg.matrix_norm(a, ord=2)).requires_grad_()
    x = torch.randn(2, _DIM, generator=gen, dtype=torch.float64, requires_grad=True)
    c = torch.randn(2, _DIM, generator=gen, dtype=torch.float64)
    return a, x, c


def _f(a, x):
    return lambda z: torch.tanh(z @ a.T + x)


def _implicit_loss(a, x, c, solver_fwd="fixed-point", solver_bwd="anderson", **kw):
    res = implicit_solve(_f(a, x), torch.zeros_like(x), solver_fwd=solver_fwd,
                         solver_bwd=solver_bwd, **{**_TIGHT, "options": _options(solver_fwd),
                                                   "options_bwd": _options(solver_bwd), **kw})
    return (res.z * c).sum(), res


@pytest.mark.parametrize("solver_bwd", sorted(SOLVERS))
def test_ift_gradient_matches_unrolled_and_finite_differences(solver_bwd):
    a, x, c = _problem()
    loss, res = _implicit_loss(a, x, c, solver_bwd=solver_bwd)
    g_a, g_x = torch.autograd.grad(loss, (a, x))
    z = torch.zeros_like(x)
    for _ in range(200):
        z = _f(a, x)(z)
    u_a, u_x = torch.autograd.grad((z * c).sum(), (a, x))
    torch.testing.assert_close(g_a, u_a, atol=1e-9, rtol=0)
    torch.testing.assert_close(g_x, u_x, atol=1e-9, rtol=0)
    # central finite difference along a random direction of x
    d = torch.randn_like(x)
    step = 1e-6
    with torch.no_grad():
        lp, _ = _implicit_loss(a, x + step * d, c)
        lm, _ = _implicit_loss(a, x - step * d, c)
    assert abs(((lp - lm) / (2 * step)).item() - (g_x * d).sum().item()) < 1e-6


def test_backward_stats_filled_in_place():
    a, x, c = _problem(1)
    loss, res = _implicit_loss(a, x, c, max_iter_bwd=50, tol_bwd=1e-10)
    iters, resid = res.bwd.iterations, res.bwd.residual
    assert (iters == -1).all() and torch.isnan(resid).all()
    loss.backward()
    assert iters is res.bwd.iterations
    assert (iters > 0).all() and (iters <= 50).all()
    assert (resid < 1e-10).all()
    assert (res.fwd.iterations > 0).all() and (res.fwd.residual < 1e-12).all()


def test_one_step_gradient_is_jacobian_free():
    """backward="one-step" gives the gradient through the last step only: w = g."""
    a, x, c = _problem(2)
    loss, res = _implicit_loss(a, x, c, backward="one-step")
    (g_x,) = torch.autograd.grad(loss, x)
    z_star = res.z.detach()
    zs = z_star.clone().requires_grad_(False)
    x2 = x.detach().requires_grad_()
    (expected,) = torch.autograd.grad((_f(a.detach(), x2)(zs) * c).sum(), x2)
    torch.testing.assert_close(g_x, expected)
    assert (res.bwd.iterations == 0).all()


def test_no_graph_under_no_grad():
    a, x, c = _problem(3)
    with torch.no_grad():
        _, res = _implicit_loss(a, x, c)
    assert not res.z.requires_grad and res.z_in is None


def test_saved_bytes_do_not_grow_with_forward_iterations():
    a, x, c = _problem(4)

    def saved_bytes(max_iter):
        total = []

        def pack(t):
            total.append(t.numel() * t.element_size())
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            _implicit_loss(a, x, c, max_iter=max_iter, tol=0.0)
        return sum(total)

    assert saved_bytes(5) == saved_bytes(60) > 0


def test_jacobian_penalty_estimates_frobenius_norm():
    a, x, c = _problem(5)
    res = implicit_solve(_f(a, x), torch.zeros_like(x), solver_fwd="fixed-point",
                         solver_bwd="anderson", **_TIGHT, options=_options("fixed-point"),
                         options_bwd=_options("anderson"))
    torch.manual_seed(0)
    est = jacobian_penalty(res.z_out, res.z_in, samples=4000)
    # exact: J = diag(1 - tanh²) A per sample; ||J||_F² / dim
    s = 1 - res.z.detach() ** 2                                  # (2, dim)
    exact = ((s[:, :, None] * a.detach()[None]) ** 2).sum(dim=(1, 2)) / _DIM
    torch.testing.assert_close(est.detach(), exact, rtol=0.1, atol=0)
    (grad,) = torch.autograd.grad(est.sum(), a)                  # differentiable w.r.t. θ
    assert grad.abs().sum() > 0


def test_unknown_backward_mode():
    a, x, c = _problem()
    with pytest.raises(ValueError, match=r"choose from \['ift', 'one-step'\]"):
        _implicit_loss(a, x, c, backward="phantom")


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_solver_call_rejects_unknown_options(name):
    """A typo is an error naming the solver and listing its valid names."""
    z0 = torch.zeros(2, 3)
    valid = solver_options(name)
    with pytest.raises(ValueError, match=rf"solver '{name}' takes no option\(s\) \['dampnig'\]; "
                                         rf"choose from {re.escape(str(valid))}"):
        solver_call(name, lambda z: 0.5 * z + 1, z0, max_iter=5, tol=1e-6, dampnig=0.5)
    z, _ = solver_call(name, lambda z: 0.5 * z + 1, z0, max_iter=100, tol=1e-10, damping=0.5,
                       check_every=1, **({"m": 3, "lam": 1e-8} if name == "anderson" else {}))
    torch.testing.assert_close(z, torch.full_like(z0, 2.0))
    assert solver_options() == ["check_every", "damping", "lam", "m", "stop"]
    assert solver_options("fixed-point") == ["check_every", "damping", "stop"]
    assert solver_options("anderson") == ["check_every", "damping", "lam", "m", "stop"]
    a, x, c = _problem()
    for key in ("options", "options_bwd"):
        with pytest.raises(ValueError, match="dampnig"):
            _implicit_loss(a, x, c, **{key: {"dampnig": 0.5}})


def test_another_solvers_option_is_an_error_not_dropped():
    """Anderson's m given to fixed-point was once silently left out: the user's setting never
    ran. It is an error naming the solver and the key, in solver_call and in implicit_solve
    (forward or backward, before any solve)."""
    z0 = torch.zeros(2, 3)
    with pytest.raises(ValueError, match=r"solver 'fixed-point' takes no option\(s\) \['lam', 'm'\]"):
        solver_call("fixed-point", lambda z: 0.5 * z + 1, z0, max_iter=5, tol=1e-6, m=3, lam=1e-8)
    a, x, c = _problem()
    calls = []

    def f(z):
        calls.append(1)
        return _f(a, x)(z)

    for solvers, opts in ((("fixed-point", "anderson"), ({"m": 3}, {})),
                          (("anderson", "fixed-point"), ({}, {"m": 3}))):
        with pytest.raises(ValueError, match=r"solver 'fixed-point' takes no option\(s\) \['m'\]"):
            implicit_solve(f, torch.zeros_like(x), solver_fwd=solvers[0], solver_bwd=solvers[1],
                           **_TIGHT, options=opts[0], options_bwd=opts[1])
    assert not calls  # refused before the forward solve ran
    _implicit_loss(a, x, c, solver_fwd="anderson", options={"m": 3})  # anderson takes it


def test_forward_and_backward_get_their_own_options(monkeypatch):
    """Each solve receives its own option set (torchdeq's f_/b_ split), not a shared one."""
    seen = []
    real = implicit.solver_call

    def spy(name, f, z0, **kw):
        seen.append({k: v for k, v in kw.items() if k not in ("max_iter", "tol", "restrict")})
        return real(name, f, z0, **kw)

    monkeypatch.setattr(implicit, "solver_call", spy)
    a, x, c = _problem(6)
    loss, res = _implicit_loss(a, x, c, options={"damping": 0.7, "check_every": 1},
                               options_bwd={"damping": 0.9, "check_every": 2, "m": 3})
    loss.backward()
    assert seen == [{"damping": 0.7, "check_every": 1}, {"damping": 0.9, "check_every": 2, "m": 3}]
    assert res.bwd.converged.all() and res.fwd.converged.all()


class _CountRows(torch.autograd.Function):
    """Identity that counts, per sample of the batch, the VJPs that pass through it."""

    @staticmethod
    def forward(ctx, z, rows, counter):
        ctx.rows, ctx.counter = rows, counter
        return z.view_as(z)

    @staticmethod
    def backward(ctx, grad):
        ctx.counter[ctx.rows] += 1
        return grad, None, None


def _restrictable_problem(batch: int = 6):
    """_f with a restrict and a counter of backward VJPs per sample; x scaled so that the
    samples need different numbers of iterations."""
    gen = torch.Generator().manual_seed(5)
    a = torch.randn(_DIM, _DIM, generator=gen, dtype=torch.float64)
    a = (0.9 * a / torch.linalg.matrix_norm(a, ord=2)).requires_grad_()
    scale = torch.logspace(-3, 0.5, batch, dtype=torch.float64)[:, None]
    x = (torch.randn(batch, _DIM, generator=gen, dtype=torch.float64) * scale).requires_grad_()
    c = torch.randn(batch, _DIM, generator=gen, dtype=torch.float64)
    vjps = torch.zeros(batch, dtype=torch.int64)

    def restrict(rows):
        return lambda z: _CountRows.apply(torch.tanh(z @ a.T + x[rows]), rows, vjps)

    return a, x, c, restrict, vjps


@pytest.mark.parametrize("solver_bwd", sorted(SOLVERS))
def test_per_sample_stop_keeps_the_implicit_gradient(solver_bwd):
    """With restrict, a sample that met tol_bwd takes no more VJPs (counted in the graph), and
    the gradient equals the batch rule's and the unrolled one's at convergence."""
    a, x, c, restrict, vjps = _restrictable_problem()
    full = restrict(torch.arange(x.shape[0]))
    grads, counts, iters = {}, {}, {}
    for stop in ("sample", "batch"):
        vjps.zero_()
        res = implicit_solve(full, torch.zeros_like(x), solver_fwd="fixed-point",
                             solver_bwd=solver_bwd, **{**_TIGHT, "tol": 1e-12, "tol_bwd": 1e-10},
                             options={"stop": stop}, options_bwd={"stop": stop, "check_every": 1},
                             restrict=restrict)
        vjps.zero_()  # the forward's tracked step is not a VJP
        grads[stop] = torch.autograd.grad((res.z * c).sum(), (a, x))
        counts[stop], iters[stop] = vjps.clone(), res.bwd.iterations.clone()
    assert iters["sample"].tolist() == iters["batch"].tolist()
    assert iters["sample"].max() > iters["sample"].min()
    # sample: its own iterations, plus the VJP that hands w to the tracked step
    assert counts["sample"].tolist() == (iters["sample"] + 1).tolist()
    assert (counts["batch"] == iters["batch"].max() + 1).all()
    z = torch.zeros_like(x)
    for _ in range(400):
        z = torch.tanh(z @ a.T + x)
    unrolled = torch.autograd.grad((z * c).sum(), (a, x))
    for g, g_batch, g_unrolled in zip(grads["sample"], grads["batch"], unrolled):
        torch.testing.assert_close(g, g_batch, atol=1e-8, rtol=0)
        torch.testing.assert_close(g, g_unrolled, atol=1e-8, rtol=0)
