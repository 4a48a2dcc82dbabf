"""Planners: factory, interface, IFT = unrolled gradients, convergence, D4 and torus symmetry,
saved-tensor memory in K."""
import json
import re

import pytest
import torch

from arm_idp.nets.planners import PLANNERS, build_planner, config_keys
from arm_idp.nets.planners.symvin import ORDER, action_permutation, group_tables, transform

_FAMILIES = ("vin", "symvin", "convgppn")
_TINY = {"vin": {"hidden": 6, "l_q": 5}, "symvin": {"hidden": 2, "l_q": 2},
         "convgppn": {"hidden": 6, "l_h": 5}}


def _family(name: str) -> str:
    return name.removeprefix("id-")


def _tiny(name: str, **extra):
    return {**_TINY[_family(name)], **extra}


def _maps(batch: int, n: int, seed: int = 0, dtype=torch.float32):
    gen = torch.Generator().manual_seed(seed)
    occupancy = (torch.rand(batch, 1, n, n, generator=gen) < 0.3).to(dtype)
    goal = torch.zeros(batch, 1, n, n, dtype=dtype)
    cells = torch.randint(n * n, (batch,), generator=gen)
    goal.view(batch, -1)[torch.arange(batch), cells] = 1.0
    occupancy.view(batch, -1)[torch.arange(batch), cells] = 0.0
    return occupancy, goal


# ---------------------------------------------------------------- factory and interface

def test_registry_names():
    assert sorted(PLANNERS) == ["convgppn", "id-convgppn", "id-symvin", "id-vin", "symvin", "vin"]


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match=r"unknown planner 'gppn'; choose from \['convgppn', "):
        build_planner("gppn", 8)


def test_unknown_config_key_lists_valid_keys():
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['l_h'\] for planner 'vin'; choose from \[.*'l_q'"):
        build_planner("vin", 8, l_h=3)


@pytest.mark.parametrize("key, value, wants", [
    ("hidden", "abc", "an integer"), ("k", 2.5, "an integer"), ("tol", "small", "a number"),
    ("solver_fwd", 3, "a string"), ("k", True, "an integer"),
])
@pytest.mark.parametrize("family", _FAMILIES)
def test_wrong_type_names_the_key_and_the_type(family, key, value, wants):
    """`--planner-opt hidden=abc` once failed as "'<' not supported between 'str' and 'int'"."""
    with pytest.raises(ValueError, match=rf"^planner 'id-{family}': {key} wants {wants}, "
                                         rf"got {re.escape(repr(value))}$"):
        build_planner("id-" + family, 8, **_tiny(family, **{key: value}))


@pytest.mark.parametrize("bad, message", [
    ({"solver_fwd": "newton"}, "solver_fwd"), ({"kernel": 4}, "kernel"), ({"k": 0}, "k must"),
    ({"backward": "phantom"}, "backward"),
    ({"damping": 2.0}, r"damping must be a number in \(0.0, 1.0\], got 2.0"),
    ({"damping_bwd": 0.0}, "damping_bwd"), ({"anderson_m": 0}, "anderson_m must be an integer"),
    ({"anderson_m_bwd": 2.5}, "anderson_m_bwd"), ({"anderson_lam": -1e-4}, "anderson_lam"),
    ({"tol": -1.0}, "tol must"), ({"tol_bwd": float("nan")}, "tol_bwd"),
    ({"check_every": -1}, "check_every must"), ({"check_every_bwd": "5"}, "check_every_bwd"),
    ({"jac_samples": -1}, "jac_samples"),
])
@pytest.mark.parametrize("family", _FAMILIES)
def test_bad_config_values(family, bad, message):
    """Every bad value fails at build time, before any forward."""
    with pytest.raises(ValueError, match=message):
        build_planner("id-" + family, 8, **_tiny(family, **bad))


def test_forward_and_backward_solver_options_are_separate():
    cfg = build_planner("id-vin", 8, damping=0.5, anderson_m_bwd=3, check_every_bwd=1).config
    assert (cfg["damping"], cfg["damping_bwd"]) == (0.5, 1.0)  # defaults: the former shared ones
    assert (cfg["anderson_m"], cfg["anderson_m_bwd"]) == (5, 3)
    assert (cfg["check_every"], cfg["check_every_bwd"]) == (5, 1)
    assert cfg["anderson_lam"] == cfg["anderson_lam_bwd"] == 1e-4


@pytest.mark.parametrize("solver_fwd", ["fixed-point", "anderson"])
def test_each_solve_of_an_implicit_planner_receives_its_own_options(solver_fwd, monkeypatch):
    """The planner hands the forward options to the forward solve and the _bwd ones to the
    backward solve, each with only the keys its solver takes (fixed-point has no m, lam)."""
    from arm_idp.nets import implicit

    seen = []
    real = implicit.solver_call

    def spy(name, f, z0, *, max_iter, tol, restrict, **options):
        seen.append((name, max_iter, tol, options))
        return real(name, f, z0, max_iter=max_iter, tol=tol, restrict=restrict, **options)

    monkeypatch.setattr(implicit, "solver_call", spy)
    planner = build_planner("id-vin", 6, **_tiny("vin", k=9, k_bwd=7, tol=1e-3, tol_bwd=1e-5,
                                                 solver_fwd=solver_fwd, solver_bwd="anderson",
                                                 damping=0.6, check_every=2, anderson_m=4,
                                                 anderson_lam=1e-3, damping_bwd=0.8,
                                                 check_every_bwd=1, anderson_m_bwd=3,
                                                 anderson_lam_bwd=1e-6))
    logits, _ = planner(*_maps(2, 6))
    logits.square().sum().backward()
    fwd = {"damping": 0.6, "check_every": 2, "stop": "sample"}
    if solver_fwd == "anderson":
        fwd.update(m=4, lam=1e-3)
    bwd = {"damping": 0.8, "check_every": 1, "m": 3, "lam": 1e-6, "stop": "sample"}
    assert seen == [(solver_fwd, 9, 1e-3, fwd), ("anderson", 7, 1e-5, bwd)]


def test_every_solver_option_has_config_fields():
    """Each option a solver takes is set by an IterConfig field and its _bwd twin, or by one
    field both solves share (stop)."""
    from arm_idp.nets.implicit import solver_options
    from arm_idp.nets.planners.common import SHARED_SOLVER_FIELDS, SOLVER_FIELDS, IterConfig

    assert sorted(SOLVER_FIELDS | SHARED_SOLVER_FIELDS) == solver_options()
    fields = set(IterConfig.__dataclass_fields__)
    assert {f + s for f in SOLVER_FIELDS.values() for s in ("", "_bwd")} <= fields
    assert set(SHARED_SOLVER_FIELDS.values()) <= fields


def test_minimum_grid_is_the_experts():
    from arm_idp.world.expert import MIN_BINS

    build_planner("vin", MIN_BINS, **_tiny("vin"))
    message = rf"bins must be an integer >= {MIN_BINS}, got {MIN_BINS - 1}"
    with pytest.raises(ValueError, match=message):
        build_planner("vin", MIN_BINS - 1, **_tiny("vin"))


def test_action_table_is_the_experts():
    """The planners read the action table from the expert, they hold no copy."""
    from arm_idp.nets.planners import common
    from arm_idp.world.expert import ACTION_DELTAS, ACTIONS

    assert common.N_ACTIONS == len(ACTIONS) == len(ACTION_DELTAS)
    assert not hasattr(common, "ACTION_DELTAS")  # one home: arm_idp.world.expert


def test_required_config_keys_exist():
    for name in PLANNERS:
        keys = set(config_keys(name))
        assert {"k", "k_bwd", "solver_fwd", "solver_bwd", "tol", "hidden", "kernel"} <= keys
        assert keys & {"l_q", "l_h"}


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_config_round_trip_rebuilds_same_planner(name):
    planner = build_planner(name, 6, **_tiny(name, k=7))
    config = json.loads(json.dumps(planner.config))
    clone = build_planner(planner.name, planner.bins, **config)
    assert clone.config == planner.config and clone.name == name and clone.bins == 6
    clone.load_state_dict(planner.state_dict())  # same architecture: keys and shapes
    occupancy, goal = _maps(2, 6)
    with torch.no_grad():
        torch.testing.assert_close(clone(occupancy, goal)[0], planner(occupancy, goal)[0])


def test_explicit_arguments_override_base_config():
    base = build_planner("id-vin", 6, **_tiny("vin", k=7)).config
    planner = build_planner("id-vin", 6, base=base, k=11)
    assert planner.config["k"] == 11 and planner.config["l_q"] == _TINY["vin"]["l_q"]


@pytest.mark.parametrize("name", sorted(PLANNERS))
def test_output_shapes_and_info(name):
    n, batch = 6, 2
    planner = build_planner(name, n, **_tiny(name, k=6))
    occupancy, goal = _maps(batch, n)
    logits, info = planner(occupancy, goal)
    assert logits.shape == (batch, 4, n, n) and logits.dtype == torch.float32
    assert info["fwd_iters"].shape == (batch,) and info["fwd_iters"].dtype == torch.int64
    assert info["fwd_residual"].shape == (batch,)
    assert info["values"].shape == (batch, 1, n, n) and not info["values"].requires_grad
    bwd_iters, bwd_residual = info["bwd_iters"], info["bwd_residual"]
    logits.logsumexp(1).sum().backward()
    assert bwd_iters is info["bwd_iters"]  # read after backward from the same tensors
    if name.startswith("id-"):
        assert ((bwd_iters >= 1) & (bwd_iters <= planner.config["k_bwd"])).all()
        assert torch.isfinite(bwd_residual).all()
        assert (info["fwd_iters"] <= 6).all()
    else:
        assert (info["fwd_iters"] == 6).all() and (bwd_iters == 6).all()
    assert all(p.grad is not None for p in planner.parameters())


# ---------------------------------------------------------------- the VIN/SymVIN contraction

def _base_value_filter(planner) -> torch.Tensor:
    """The learned value filter parameter of a VIN or SymVIN (SymVIN's base filter ψ)."""
    w = planner.family.q_value
    return w if isinstance(w, torch.nn.Parameter) else w.weight


@pytest.mark.parametrize("name", ["vin", "symvin"])
def test_contract_on_is_todays_l1_contraction_and_off_uses_the_filter_as_learned(name):
    from arm_idp.nets.planners.common import l1_contract

    torch.manual_seed(0)
    on = build_planner(name, 6, **_tiny(name, k=5))
    with torch.no_grad():
        _base_value_filter(on).mul_(10.0)  # L1 norms well above 1: the two options differ
    planners = {(contract, k): build_planner(name, 6, base=on.config, k=k, contract=contract)
                for contract in (True, False) for k in (5, 20)}
    for planner in planners.values():
        planner.load_state_dict(on.state_dict())  # one set of weights: the option adds none
    assert on.config["contract"] is True and planners[False, 5].config["contract"] is False
    maps = _maps(2, 6, seed=4)
    with torch.no_grad():
        w_on = planners[True, 5].family.encode(*maps)["w_v"]
        w_off = planners[False, 5].family.encode(*maps)["w_v"]
        base = _base_value_filter(on)
        contracted = l1_contract(base, on.config["discount"])
        if name == "symvin":  # SymVIN contracts its base filter, then expands it over D4
            expand = on.family.q_value.expanded
            base, contracted = expand(base)[0], expand(contracted)[0]
        values = {key: p(*maps)[1]["values"].abs().max().item() for key, p in planners.items()}
    torch.testing.assert_close(w_off, base, rtol=0, atol=0)  # off: used as learned
    torch.testing.assert_close(w_on, contracted, rtol=0, atol=0)  # on: as today
    assert w_on.abs().flatten(1).sum(1).max() <= on.config["discount"] + 1e-6
    assert w_off.abs().flatten(1).sum(1).max() > 1.0
    # unrolled values: bounded by the contraction when on, growing with K when off
    assert values[False, 20] > 100 * values[False, 5]
    assert values[True, 20] < 2 * values[True, 5]


@pytest.mark.parametrize("family", ["vin", "symvin"])
def test_implicit_planners_refuse_contract_off(family):
    with pytest.raises(ValueError, match=rf"^planner 'id-{family}' needs contract=true: without it "
                                         rf"the step need not have a fixed point .*'{family}'"):
        build_planner("id-" + family, 6, **_tiny(family, contract=False))
    assert build_planner("id-" + family, 6, **_tiny(family, contract=True)).config["contract"]


def test_contract_is_a_vin_and_symvin_option_only():
    with pytest.raises(ValueError, match=r"unknown config key\(s\) \['contract'\] for planner"):
        build_planner("convgppn", 6, **_tiny("convgppn", contract=False))


def test_jacobian_penalty_in_info():
    planner = build_planner("id-vin", 6, **_tiny("vin", jac_samples=2))
    _, info = planner(*_maps(2, 6))
    assert info["jac_penalty"].shape == (2,) and info["jac_penalty"].requires_grad


def test_bad_input_shape():
    planner = build_planner("vin", 6, **_tiny("vin"))
    with pytest.raises(ValueError, match=r"occupancy must be \(B, 1, n, n\)"):
        planner(torch.zeros(2, 6, 6), torch.zeros(2, 6, 6))


# ---------------------------------------------------------------- gradients

def _cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0).item()


@pytest.mark.parametrize("family", _FAMILIES)
def test_implicit_gradient_matches_unrolled(family):
    """At a tightly converged fixed point of a contractive step, IFT gradients equal the unrolled
    ones (cosine >= 0.999) for every parameter and for the input occupancy (float64)."""
    n = 6
    extra = {"recurrent_gain": 0.3} if family == "convgppn" else {}
    adp = build_planner(family, n, **_tiny(family, k=150, **extra)).double()
    idp = build_planner("id-" + family, n, **_tiny(family, k=400, k_bwd=400, tol=1e-12,
                                                   tol_bwd=1e-12, anderson_lam=1e-10,
                                                   anderson_lam_bwd=1e-10, check_every=1,
                                                   check_every_bwd=1, **extra)).double()
    idp.load_state_dict(adp.state_dict())
    occupancy, goal = _maps(2, n, seed=1, dtype=torch.float64)
    target = torch.randn(2, 4, n, n, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    grads = []
    for planner in (adp, idp):
        occ = occupancy.clone().requires_grad_()
        logits, info = planner(occ, goal)
        loss = (logits.log_softmax(1) * target.softmax(1)).sum()
        params = list(planner.parameters())
        grads.append(torch.autograd.grad(loss, params + [occ]))
    assert (info["fwd_residual"] < 1e-12).all()
    names = [name for name, _ in adp.named_parameters()] + ["occupancy"]
    scale = max(g.abs().max().item() for g in grads[0])
    for name, g_adp, g_idp in zip(names, *grads):
        # SymVIN's loss is invariant to some biases (uniform logit shifts): both must be zero
        if g_adp.abs().max() < 1e-10 * scale and name.endswith("bias"):
            assert g_idp.abs().max() < 1e-10 * scale, name
            continue
        assert _cosine(g_adp, g_idp) >= 0.999, name


@pytest.mark.parametrize("family", _FAMILIES)
def test_explicit_and_implicit_iterate_the_same_recurrence(family):
    """Unrolled far enough, ADP reaches IDP's fixed point: same logits and values."""
    n = 6
    adp = build_planner(family, n, **_tiny(family, k=200)).double()
    idp = build_planner("id-" + family, n, **_tiny(family, k=400, tol=1e-12, check_every=1)).double()
    idp.load_state_dict(adp.state_dict())
    maps = _maps(2, n, seed=5, dtype=torch.float64)
    with torch.no_grad():
        (la, ia), (li, ii) = adp(*maps), idp(*maps)
    torch.testing.assert_close(la, li, atol=1e-8, rtol=1e-8)
    torch.testing.assert_close(ia["values"], ii["values"], atol=1e-8, rtol=1e-8)


# ---------------------------------------------------------------- convergence at init

@pytest.mark.parametrize("n", [18, 36])
@pytest.mark.parametrize("name", [name for name in sorted(PLANNERS) if name.startswith("id-")])
def test_forward_converges_at_init(name, n):
    torch.manual_seed(n)
    planner = build_planner(name, n)  # default config
    with torch.no_grad():
        _, info = planner(*_maps(2, n, seed=n))
    cfg = planner.config
    assert (info["fwd_residual"] < cfg["tol"]).all()
    assert (info["fwd_iters"] <= cfg["k"]).all()


@pytest.mark.parametrize("family", _FAMILIES)
def test_anderson_forward_agrees_with_fixed_point(family):
    n = 6
    sols = []
    for solver in ("fixed-point", "anderson"):
        torch.manual_seed(0)
        planner = build_planner("id-" + family, n, **_tiny(family, k=300, tol=1e-10,
                                                           solver_fwd=solver, anderson_lam=1e-10,
                                                           check_every=1)).double()
        with torch.no_grad():
            logits, info = planner(*_maps(2, n, dtype=torch.float64))
        assert (info["fwd_residual"] < 1e-10).all()
        sols.append(logits)
    torch.testing.assert_close(sols[0], sols[1], atol=1e-7, rtol=1e-7)


# ---------------------------------------------------------------- symmetry

def test_group_tables_form_d4():
    compose, inverse = group_tables()
    sigma = action_permutation()
    assert sorted(set(compose[g][h] for g in range(ORDER) for h in range(ORDER))) == list(range(ORDER))
    for g in range(ORDER):
        assert compose[g][inverse[g]] == 0 and compose[inverse[g]][g] == 0
        for h in range(ORDER):
            # the action permutation is a homomorphism: σ_{gh} = σ_g σ_h
            assert sigma[compose[g][h]] == tuple(sigma[g][sigma[h][a]] for a in range(4))
    assert sigma[1] != sigma[0] and sorted(sigma[1]) == [0, 1, 2, 3]


@pytest.mark.parametrize("name", ["symvin", "id-symvin"])
def test_symvin_d4_equivariance(name):
    """T_g maps -> logits T_g with actions permuted by σ_g, for all 8 elements (float32)."""
    n = 8
    torch.manual_seed(0)
    planner = build_planner(name, n, **_tiny(name, k=20, tol=0.0))
    occupancy, goal = _maps(2, n, seed=3)
    sigma = action_permutation()
    with torch.no_grad():
        logits, info = planner(occupancy, goal)
        scale = logits.abs().max()
        assert scale > 1e-2
        for g in range(ORDER):
            logits_g, info_g = planner(transform(occupancy, g), transform(goal, g))
            expected = torch.empty_like(logits)
            for a in range(4):
                expected[:, sigma[g][a]] = transform(logits[:, a], g)
            assert (logits_g - expected).abs().max() <= 1e-4, f"element {g}"
            torch.testing.assert_close(info_g["values"], transform(info["values"], g), atol=1e-4, rtol=0)


def test_plain_vin_is_not_d4_equivariant():
    """The equivariance test can fail: a plain VIN breaks it."""
    torch.manual_seed(0)
    planner = build_planner("vin", 8, **_tiny("vin", k=10))
    occupancy, goal = _maps(2, 8, seed=3)
    sigma = action_permutation()
    with torch.no_grad():
        logits, _ = planner(occupancy, goal)
        logits_g, _ = planner(transform(occupancy, 1), transform(goal, 1))
    expected = torch.stack([transform(logits[:, sigma[1].index(a)], 1) for a in range(4)], 1)
    assert (logits_g - expected).abs().max() > 1e-3


@pytest.mark.parametrize("name", sorted(PLANNERS))
@pytest.mark.parametrize("shift", [(1, 0), (2, 5)])
def test_torus_roll_equivariance(name, shift):
    n = 7
    torch.manual_seed(0)
    planner = build_planner(name, n, **_tiny(name, k=12, tol=0.0))
    occupancy, goal = _maps(2, n, seed=4)
    roll = lambda t: torch.roll(t, shifts=shift, dims=(-2, -1))  # noqa: E731
    with torch.no_grad():
        logits, _ = planner(occupancy, goal)
        logits_r, _ = planner(roll(occupancy), roll(goal))
    torch.testing.assert_close(logits_r, roll(logits), atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------- memory

def _saved_bytes(planner, occupancy, goal) -> int:
    total = []

    def pack(t):
        total.append(t.numel() * t.element_size())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        logits, _ = planner(occupancy, goal)
    logits.sum().backward()
    return sum(total)


@pytest.mark.parametrize("family", _FAMILIES)
def test_saved_bytes_linear_in_k_for_adp_constant_for_idp(family):
    n = 6
    occupancy, goal = _maps(2, n)
    adp = [_saved_bytes(build_planner(family, n, **_tiny(family, k=k)), occupancy, goal)
           for k in (4, 8, 12)]
    assert adp[2] - adp[1] == adp[1] - adp[0] > 0
    idp = [_saved_bytes(build_planner("id-" + family, n, **_tiny(family, k=k, tol=0.0)),
                        occupancy, goal) for k in (4, 40)]
    assert idp[0] == idp[1] < adp[0]


# ---------------------------------------------------------------- benchmark CLI

def test_bench_planners_cli(tmp_path, capsys):
    from arm_idp.bench.planners import main

    out = tmp_path / "bench.json"
    assert main(["--families", "vin", "--bins", "6", "--ks", "3", "80", "--repeats", "1",
                 "--warmup", "0", "--batch-size", "2", "--device", "cpu", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    rows = {(r["planner"], r["k"]): r for r in report["rows"]}
    assert set(rows) == {("vin", 3), ("id-vin", 3), ("vin", 80), ("id-vin", 80)}
    assert rows[("vin", 80)]["saved_mb"] > rows[("vin", 3)]["saved_mb"]        # ADP grows with K
    assert rows[("id-vin", 80)]["saved_mb"] == rows[("id-vin", 3)]["saved_mb"]  # IDP does not
    assert rows[("vin", 80)]["fwd_iters"] == 80 and rows[("id-vin", 80)]["fwd_iters"] <= 80
    assert all(r["peak_mb"] > 0 and r["forward_ms"] > 0 for r in rows.values())
    assert {c["check"] for c in report["targets"]} >= {"IDP/ADP step time at K=80"}
    assert "IDP/ADP peak memory at K=80" in capsys.readouterr().out


def test_bench_planners_bad_family(capsys):
    from arm_idp.bench.planners import main

    with pytest.raises(SystemExit) as err:
        main(["--families", "spt"])
    assert err.value.code == 2
    assert "unknown families ['spt']" in capsys.readouterr().err


@pytest.mark.parametrize("family", ["vin", "symvin", "convgppn"])
def test_implicit_planner_computes_each_sample_until_it_converges(family):
    """Per-sample stopping in a planner: the step runs on each sample only until its own
    residual met tol (counted where the step runs, on the samples it was given), and the plans
    are those of the batch rule, whose batch ran until the slowest sample converged."""
    n, batch = 8, 8
    maps = _maps(batch, n, seed=3)
    computed, out = [], {}
    for stop in ("sample", "batch"):
        torch.manual_seed(0)  # the same weights for both rules
        planner = build_planner("id-" + family, n, **_tiny(family, k=200, tol=1e-5,
                                                             check_every=1, stop=stop))
        planner.double().eval()
        step = planner.family.step
        planner.family.step = lambda z, x, step=step: computed.append(z.shape[0]) or step(z, x)
        computed.clear()
        with torch.no_grad():
            logits, info = planner(*(m.double() for m in maps))
        out[stop] = logits, info["fwd_iters"], sum(computed)
    (logits, iters, work), (logits_b, iters_b, work_b) = out["sample"], out["batch"]
    assert bool(info["fwd_converged"].all()) and iters.max() > iters.min()
    assert iters.tolist() == iters_b.tolist()
    assert work == int(iters.sum()) and work_b == batch * int(iters.max())
    torch.testing.assert_close(logits, logits_b, atol=1e-3, rtol=1e-3)
    assert (logits.argmax(1) == logits_b.argmax(1)).float().mean() > 0.99


@pytest.mark.parametrize("family", ["vin", "symvin", "convgppn"])
def test_step_in_chunks_gives_the_same_plans_and_gradients(family, monkeypatch):
    """On a CPU a step over many cells runs in chunks of samples (common._CHUNK_CELLS): the
    logits, solver statistics and implicit gradients are those of the step in one piece."""
    from arm_idp.nets.planners import common

    n, batch = 8, 5
    maps = tuple(m.double() for m in _maps(batch, n, seed=4))
    results = []
    for cells in (10 ** 9, 2 * n * n):  # one piece; chunks of 2, 2, 1 samples
        monkeypatch.setattr(common, "_CHUNK_CELLS", cells)
        torch.manual_seed(0)
        planner = build_planner("id-" + family, n, **_tiny(family, k=60, tol=1e-6)).double()
        logits, info = planner(*maps)
        logits.square().sum().backward()
        grads = [p.grad.clone() for p in planner.parameters()]
        results.append((logits.detach(), info["fwd_iters"], info["bwd_iters"], grads))
    (l1, f1, b1, g1), (l2, f2, b2, g2) = results
    torch.testing.assert_close(l1, l2, atol=1e-10, rtol=0)
    assert f1.tolist() == f2.tolist() and b1.tolist() == b2.tolist()
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)
