"""Fixed-point solvers: agreement, convergence bookkeeping, divergence errors, registry."""
import pytest
import torch

from arm_idp.nets.solvers import SOLVERS, SolverDivergedError, anderson, fixed_point, get_solver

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
def test_max_iter_without_checks_batch_rule(name):
    """stop="batch" with check_every=0 never stops early: the residual keeps falling below tol."""
    f, z0 = _contraction(seed=4)
    _, early = get_solver(name)(f, z0, max_iter=100, tol=1e-3, check_every=1, stop="batch")
    _, full = get_solver(name)(f, z0, max_iter=100, tol=1e-3, check_every=0, stop="batch")
    assert (early.iterations == full.iterations).all()  # first crossing is the same
    assert (full.residual < early.residual).all()       # but the full run went on
    assert full.evaluations == 3 * 100


def _restrictable(seed: int = 0, batch: int = 6):
    """The contraction of `_contraction`, with `restrict` and a counter of samples evaluated;
    its samples need very different numbers of iterations (b scaled from 0.01 to 3)."""
    gen = torch.Generator().manual_seed(seed)
    a = torch.randn(_DIM, _DIM, generator=gen, dtype=torch.float64)
    a = 0.9 * a / torch.linalg.matrix_norm(a, ord=2)
    b = torch.randn(batch, _DIM, generator=gen, dtype=torch.float64)
    b = b * torch.logspace(-2, 0.5, batch, dtype=torch.float64)[:, None]
    computed = torch.zeros(batch, dtype=torch.int64)  # evaluations of f per sample

    def restrict(rows):
        def f(z):
            computed[rows] += 1
            return torch.tanh(z @ a.T + b[rows])
        return f

    return restrict(torch.arange(batch)), restrict, torch.zeros(batch, _DIM, dtype=torch.float64), computed


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_stopped_samples_are_not_computed(name):
    """With restrict, each sample costs its own iterations (counted where f runs), not the
    batch's slowest: a mutation that keeps computing stopped samples fails here."""
    f, restrict, z0, computed = _restrictable()
    _, info = get_solver(name)(f, z0, max_iter=200, tol=1e-8, check_every=1, restrict=restrict)
    assert bool(info.converged.all())
    assert info.iterations.max() >= info.iterations.min() + 8   # the samples differ
    assert computed.tolist() == info.iterations.tolist()        # each stopped when it converged
    assert info.evaluations == int(computed.sum())
    # checking every 4th iteration: a stopped sample goes on until the next check, no longer
    computed.zero_()
    _, info4 = get_solver(name)(f, z0, max_iter=200, tol=1e-8, check_every=4, restrict=restrict)
    last = (info4.iterations + 3) // 4 * 4
    assert computed.tolist() == last.tolist()
    # the batch rule computes every sample until the slowest converged
    computed.zero_()
    _, batch = get_solver(name)(f, z0, max_iter=200, tol=1e-8, check_every=1, stop="batch",
                                restrict=restrict)
    assert (computed == batch.iterations.max()).all()
    assert (batch.iterations == info.iterations).all()


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_per_sample_stop_reaches_the_fixed_point_of_the_cap(name):
    """Per-sample stopping gives the fixed point that running every sample to the cap gives,
    within the tolerance (for a contraction of modulus L: error <= L / (1 - L) residual)."""
    f, restrict, z0, _ = _restrictable(seed=1)
    tol = 1e-5
    z, info = get_solver(name)(f, z0, max_iter=400, tol=tol, restrict=restrict)
    z_cap, cap = get_solver(name)(f, z0, max_iter=400, tol=0.0, restrict=restrict)
    assert bool(info.converged.all()) and (cap.iterations == 400).all()
    error = (z - z_cap).norm(dim=1) / z_cap.norm(dim=1)
    assert (error < 0.9 / 0.1 * tol).all() and (info.residual < tol).all()
    assert (info.iterations < 400).all()


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_per_sample_results_do_not_depend_on_checks_batch_or_restrict(name):
    """A sample's result is its own: the same for any check_every, with or without restrict,
    and solved within its batch or alone."""
    f, restrict, z0, _ = _restrictable(seed=2)
    solve = get_solver(name)
    ref, ref_info = solve(f, z0, max_iter=300, tol=1e-6, check_every=1, restrict=restrict)
    for kwargs in ({"check_every": 0}, {"check_every": 7}, {"check_every": 3, "restrict": None}):
        z, info = solve(f, z0, max_iter=300, tol=1e-6, **{"restrict": restrict, **kwargs})
        torch.testing.assert_close(z, ref, atol=1e-12, rtol=0)
        assert info.iterations.tolist() == ref_info.iterations.tolist()
        torch.testing.assert_close(info.residual, ref_info.residual, atol=1e-14, rtol=0)
    rows = torch.tensor([4, 1])
    alone, alone_info = solve(restrict(rows), z0[rows], max_iter=300, tol=1e-6)
    torch.testing.assert_close(alone, ref[rows], atol=1e-12, rtol=0)
    assert alone_info.iterations.tolist() == ref_info.iterations[rows].tolist()


def test_exactly_k_without_tolerance():
    """tol 0: no sample stops, both rules run max_iter iterations and agree."""
    f, restrict, z0, computed = _restrictable(seed=3)
    z, info = fixed_point(f, z0, max_iter=25, tol=0.0, restrict=restrict)
    assert (computed == 25).all() and (info.iterations == 25).all() and not info.converged.any()
    z_batch, _ = fixed_point(f, z0, max_iter=25, tol=0.0, stop="batch")
    assert torch.equal(z, z_batch)


def test_unknown_stop_rule():
    f, z0 = _contraction()
    with pytest.raises(ValueError, match=r"fixed-point: stop must be one of \['sample', 'batch'\]"):
        fixed_point(f, z0, max_iter=10, tol=1e-3, stop="never")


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
