"""Fixed-point solvers: agreement, convergence bookkeeping, divergence errors, registry."""
import pytest
import torch

from arm_idp.solvers import SOLVERS, SolverDivergedError, anderson, fixed_point, get_solver

_DIM = 12


def _contraction(seed: int = 0, batch: int = 3):
    """A nonlinear contraction f(z) = tanh(A z + b) per sample (||A||_2 = 0.7), float64."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(_DIM, _DIM, generator=gen, dtype=torch.float64)
    a = 0.7 * a / torch.linalg.matrix_norm(a, ord=2)
    b = torch.randn(batch, _DIM, generator=gen, dtype=torch.float64)
    return lambda z: torch.tanh(z @ a.T + b), torch.zeros(batch, _DIM, dtype=torch.float64)


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_solver_reaches_fixed_point(name):
    f, z0 = _contraction()
    z, info = get_solver(name)(f, z0, max_iter=200, tol=1e-12, check_every=1)
    assert torch.allclose(f(z), z, atol=1e-10)
    assert bool(info.converged.all())
    assert (info.residual < 1e-12).all()
    assert info.iterations.shape == (3,) and info.iterations.dtype == torch.int64
    assert (info.iterations < 200).all()


def test_anderson_and_fixed_point_agree():
    f, z0 = _contraction(seed=1)
    z_fp, _ = fixed_point(f, z0, max_iter=300, tol=1e-13, check_every=1)
    z_aa, _ = anderson(f, z0, max_iter=300, tol=1e-13, check_every=1, m=5, lam=1e-8)
    torch.testing.assert_close(z_aa, z_fp, atol=1e-10, rtol=0)


def test_damping_reaches_same_point():
    f, z0 = _contraction(seed=2)
    z1, _ = fixed_point(f, z0, max_iter=300, tol=1e-13, check_every=1)
    z2, _ = fixed_point(f, z0, max_iter=600, tol=1e-13, check_every=1, damping=0.5)
    torch.testing.assert_close(z1, z2, atol=1e-10, rtol=0)


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_iterations_are_per_sample(name):
    """A sample that starts at its fixed point converges at iteration 1; others take longer."""
    f, z0 = _contraction(seed=3)
    z_star, _ = fixed_point(f, z0, max_iter=300, tol=1e-14, check_every=1)
    start = z0.clone()
    start[0] = z_star[0]
    _, info = get_solver(name)(f, start, max_iter=300, tol=1e-8, check_every=1)
    assert info.iterations[0] == 1
    assert (info.iterations[1:] > 1).all()


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_max_iter_without_checks(name):
    """check_every=0 never stops early: the residual keeps falling below tol."""
    f, z0 = _contraction(seed=4)
    _, early = get_solver(name)(f, z0, max_iter=100, tol=1e-3, check_every=1)
    _, full = get_solver(name)(f, z0, max_iter=100, tol=1e-3, check_every=0)
    assert (early.iterations == full.iterations).all()  # first crossing is the same
    assert (full.residual < early.residual).all()       # but the full run went on


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_non_finite_residual_raises(name):
    def f(z):
        return z * 1e200 + 1e200  # overflows to inf within a few steps

    z0 = torch.ones(2, _DIM, dtype=torch.float64)
    with pytest.raises(SolverDivergedError, match=rf"{name}: non-finite residual by iteration \d+"):
        get_solver(name)(f, z0, max_iter=50, tol=1e-6, check_every=3)
    assert issubclass(SolverDivergedError, FloatingPointError)


def test_nan_raises_without_checks():
    z0 = torch.ones(2, _DIM)
    with pytest.raises(SolverDivergedError, match="fixed-point"):
        fixed_point(lambda z: z * float("nan"), z0, max_iter=4, tol=1e-3, check_every=0)


def test_unknown_solver_lists_names():
    with pytest.raises(ValueError, match=r"unknown solver 'broyden'; choose from \['anderson', 'fixed-point'\]"):
        get_solver("broyden")


def test_options_are_keyword_only():
    f, z0 = _contraction()
    with pytest.raises(TypeError):
        fixed_point(f, z0, 10, 1e-3)  # positional max_iter
    with pytest.raises(TypeError):
        fixed_point(f, z0, max_iter=10, tol=1e-3, m=5)  # not a fixed-point option


@pytest.mark.parametrize("bad", [{"max_iter": 0}, {"damping": 0.0}, {"damping": 1.5}])
def test_bad_arguments(bad):
    f, z0 = _contraction()
    kwargs = {"max_iter": 10, "tol": 1e-3, **bad}
    with pytest.raises(ValueError):
        fixed_point(f, z0, **kwargs)
