"""Mappers: shapes at 18 and 36 bins, gradients to the image, circular heads, config round trip;
the kinematic lift against forward kinematics and docs/spec.md §5, its locality and its exact symmetry."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from arm_idp.nets.mapper import MAPPERS, build_mapper
from arm_idp.nets.mapper.kinematic import (
    LIFT_CHANNELS,
    LINK_CHANNELS,
    REACH_TAU,
    RINGS,
    KinematicConfig,
    KinematicLift,
    block_dilations,
    level_factors,
    reach_loss,
    sweep_pixels,
)
from arm_idp.world import cspace, render, scene

S = 96
_TINY = {
    "unet-image": dict(width=4, levels=3),
    "unet": dict(width=4, levels=2, blocks=1),
    "resfc": dict(width=4, levels=3, hidden=32, grid=6, dec_channels=8, dec_blocks=1),
}


def _blobs(rng: np.random.Generator, b: int = 2, size: int = S) -> torch.Tensor:
    """(b, 1, size, size) binary images of a few random discs (obstacle-like, not noise)."""
    c = (np.arange(size) + 0.5) * 2 / size - 1
    x, y = np.meshgrid(c, -c)  # docs/spec.md §5: row 0 is +y
    out = np.zeros((b, 1, size, size), np.float32)
    for i in range(b):
        for _ in range(4):
            cx, cy = rng.uniform(-0.9, 0.9, 2)
            out[i, 0] += (x - cx) ** 2 + (y - cy) ** 2 < rng.uniform(0.05, 0.2) ** 2
    return torch.from_numpy(np.minimum(out, 1))


@pytest.mark.parametrize("bins", [18, 36])
@pytest.mark.parametrize("name", sorted(MAPPERS))
def test_shape_and_gradient_to_the_image(name, bins):
    m = build_mapper(bins, name, **_TINY[name])
    x = torch.rand(2, 1, S, S, requires_grad=True)
    y = m(x)
    assert y.shape == (2, 1, bins, bins) and y.dtype == torch.float32
    assert torch.isfinite(y).all()
    y[1].sum().backward()
    assert x.grad[1].abs().sum() > 0 and x.grad[0].abs().sum() == 0  # samples stay apart


def test_kinematic_gradient_reaches_only_pixels_within_the_arms_reach():
    """The image reaches the logits only through the lift's pixel lists, all within the arm's
    reach plus the widest ring: pixels outside get no gradient; inside, the maxima and minima of
    each cell's pixels (dozens at least) do."""
    m = build_mapper(18, "unet", **_TINY["unet"])
    x = torch.rand(1, 1, S, S, requires_grad=True)
    m(x).sum().backward()
    c = (torch.arange(S) + 0.5) * 2 / S - 1
    radius = torch.hypot(c[None, :], c[:, None])  # pixel centre distance from the base
    arm = scene.arm_xml_config()
    reach = sum(arm.link_lengths) + arm.link_radius + 0.02 + (RINGS[-1] + 0.01) * 2 / S
    grad = x.grad[0, 0].abs()
    assert grad[radius > reach].sum() == 0
    assert (grad[radius < sum(arm.link_lengths)] > 0).sum() > 50


@pytest.mark.parametrize("name", sorted(MAPPERS))
def test_last_conv_is_circular(name):
    """An impulse at the first column (row) of the head's input reaches the last column (row)."""
    head = build_mapper(8, name, **_TINY[name]).head
    h = torch.zeros(1, head.in_channels, 8, 8)
    h[..., 3, 0] = h[..., 0, 5] = 1
    with torch.no_grad():
        d = head(h) - head(torch.zeros_like(h))
    assert d[0, 0, 3, -1] != 0 and d[0, 0, -1, 5] != 0


@pytest.mark.parametrize("bins", [18, 36])
def test_kinematic_cspace_network_commutes_with_torus_rolls(bins):
    """Circular on both axes and strided by factors dividing 9: rolls by 9 cells commute."""
    torch.manual_seed(0)
    m = build_mapper(bins, "unet").eval()
    assert math.prod(level_factors(bins, m.cfg.levels)) == 9
    f = torch.rand(2, LIFT_CHANNELS, bins, bins)
    with torch.no_grad():
        y = m.cspace(f)
        for dims in (-2, -1):
            rolled = m.cspace(f.roll(9, dims))
            torch.testing.assert_close(rolled, y.roll(9, dims), atol=1e-4, rtol=1e-4)
    assert y.std() > 1e-3  # not a constant that commutes with everything


@pytest.mark.parametrize("name", sorted(MAPPERS))
def test_default_config_builds_and_round_trips(name):
    m = build_mapper(18, name)
    m2 = build_mapper(m.bins, m.name, **m.config)
    assert m2.config == m.config and m.name == name
    m2.load_state_dict(m.state_dict())  # same architecture, same parameter names
    x = torch.rand(1, 1, S, S)
    torch.testing.assert_close(m.eval()(x), m2.eval()(x))


def test_bad_config():
    with pytest.raises(TypeError):
        build_mapper(18, widht=4)
    with pytest.raises(TypeError):  # a resfc key is not a unet key
        build_mapper(18, "unet-image", hidden=32)
    with pytest.raises(ValueError, match=r"resfc.*unet.*unet-image"):
        build_mapper(18, name="resnet")
    with pytest.raises(ValueError, match="bins"):
        build_mapper(3)
    with pytest.raises(ValueError, match="resize"):
        build_mapper(18, "unet-image", resize="cubic")
    with pytest.raises(ValueError, match="label"):
        build_mapper(18, "unet", label="exact")
    assert sorted(MAPPERS) == ["resfc", "unet", "unet-image"]


@pytest.mark.parametrize(
    "name, key, value",
    [("unet-image", "width", "x"), ("resfc", "dropout", "0.1"), ("unet", "levels", 2.0),
     ("unet-image", "norm", 1)],
)
def test_wrong_type_names_the_key_and_the_type(name, key, value):
    """A string from `--mapper-opt width=x` once failed deep inside as a str/int comparison."""
    wants = {"dropout": "a number", "norm": "true or false"}.get(key, "an integer")
    with pytest.raises(ValueError, match=rf"^mapper '{name}': {key} wants {wants}, got "):
        build_mapper(18, name, **{key: value})


@pytest.mark.parametrize("name", ["unet-image", "resfc"])
def test_bce_falls_on_tiny_batch(name):
    torch.manual_seed(0)
    bins = 18
    m = build_mapper(bins, name, **_TINY[name])
    image = (torch.rand(4, 1, S, S) < 0.1).float()
    # arbitrary per-sample targets: the mapper must be able to memorise four of them
    target = (torch.rand(4, 1, bins, bins) < 0.3).float()
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss = F.binary_cross_entropy_with_logits(m(image), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    # well below the best constant prediction's BCE (entropy of p = 0.3, about 0.61)
    assert losses[-1] < 0.5 * losses[0] and losses[-1] < 0.35


def test_kinematic_learns_what_its_lift_sees():
    """A target the lift determines (an obstacle pixel within +0.5 px of the label's reach) is
    learnt in a few steps."""
    torch.manual_seed(0)
    m = build_mapper(18, "unet", **_TINY["unet"])
    image = _blobs(np.random.default_rng(0), 4)
    with torch.no_grad():
        f = m.lift(image)
    ring = RINGS.index(0.5)
    target = (torch.maximum(f[:, ring], f[:, LINK_CHANNELS + ring]) >= 0.5).float()[:, None]
    assert 0.05 < target.mean() < 0.95
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    for _ in range(40):
        loss = F.binary_cross_entropy_with_logits(m(image), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.15


@pytest.mark.parametrize("name", sorted(MAPPERS))
def test_mapper_takes_the_image_size_it_was_built_for(name):
    m = build_mapper(8, name, **_TINY[name], image_size=64)
    assert m(torch.rand(2, 1, 64, 64)).shape == (2, 1, 8, 8) and m.config["image_size"] == 64
    message = r"mapper expects \(B, 1, 64, 64\) images, got \(2, 1, 96, 96\)"
    with pytest.raises(ValueError, match=message):
        m(torch.rand(2, 1, 96, 96))


@pytest.mark.parametrize("name", ["unet-image", "resfc"])
def test_too_many_levels_for_the_image(name):
    with pytest.raises(ValueError, match="shrinks a 12-pixel image"):
        build_mapper(8, name, **{**_TINY[name], "levels": 4}, image_size=12)


def test_default_image_size_is_the_scenes():
    for name in MAPPERS:
        assert build_mapper(8, name).config["image_size"] == scene.IMAGE_SIZE


# --- the kinematic lift ---------------------------------------------------------------------


def _lift(bins: int, **cfg) -> KinematicLift:
    return KinematicLift(bins, KinematicConfig(**cfg))


def _cell_distances(bins: int, i: int, j: int, label: str = "swept") -> tuple[np.ndarray, ...]:
    """(S, S) px distances d of every pixel for row i's link 1 and cell (i, j)'s link 2 (inf:
    beyond the widest ring)."""
    idx1, dist1, idx2, dist2 = sweep_pixels(bins, label, S)
    out = []
    for idx, dist in ((idx1[i], dist1[i]), (idx2[i * bins + j], dist2[i * bins + j])):
        full = np.full(S * S, np.inf)
        keep = np.isfinite(dist)
        full[idx[keep]] = dist[keep]
        out.append(full.reshape(S, S))
    return tuple(out)


def _link_distance(q: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(size, size) m from every docs/spec.md §5 pixel centre to link 1 and to link 2 at q."""
    c = (np.arange(size) + 0.5) * 2 / size - 1
    centres = np.stack(np.meshgrid(c, -c), -1)  # (row, col, 2): row 0 is +y
    elbow, tip = scene.forward_kinematics(q)
    out = []
    for a, b in ((np.zeros(2), elbow), (elbow, tip)):
        t = np.clip(((centres - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        out.append(np.linalg.norm(centres - (a + t[..., None] * (b - a)), axis=-1))
    return out[0], out[1]


@pytest.mark.parametrize("bins", [18, 36])
def test_lift_covers_the_arm_at_every_configuration_of_the_closed_cell(bins):
    """Every pixel under the arm (scene.forward_kinematics, tested against MuJoCo) at any
    configuration of the closed cell, corners included, has d <= 0 for its link; the arm's mirror
    image in y (the classic flip) mostly does not (link 1); and every pixel with d <= 0 is near the arm at
    some configuration of the cell (within the radius plus twice the finest inflation)."""
    rng = np.random.default_rng(1)
    radius = scene.arm_xml_config().link_radius
    (_, infl1), (_, infl2) = cspace.finest_checks(bins)
    step = 2 * np.pi / bins
    for _ in range(6):
        i, j = rng.integers(bins, size=2)
        d1, d2 = _cell_distances(bins, i, j)
        frac = np.concatenate([[[0, 0], [1, 1], [0, 1]], rng.random((5, 2))])
        near1, near2 = np.full((S, S), np.inf), np.full((S, S), np.inf)
        for f in frac:
            q = (np.array([i, j]) + f) * step
            a1, a2 = _link_distance(q, S)
            assert (d1[a1 <= radius] <= 1e-9).all() and (d2[a2 <= radius] <= 1e-9).all()
            m1, _ = _link_distance(q * [-1, -1], S)
            if abs(np.sin(q[0])) > 0.3:  # link 1 off the x axis: its mirror is rows away
                assert (d1[m1 <= radius] <= 0).mean() < 0.2  # only pixels at the base
        for f in np.stack(np.meshgrid(*[np.linspace(0, 1, 41)] * 2), -1).reshape(-1, 2):
            a1, a2 = _link_distance((np.array([i, j]) + f) * step, S)
            near1, near2 = np.minimum(near1, a1), np.minimum(near2, a2)
        # the dense sample's gaps are at most (L1 + L2) * step / 80 from the sweep
        gap = sum(scene.arm_xml_config().link_lengths) * step / 80
        assert (near1[d1 <= 0] <= radius + 2 * infl1 + gap).all()
        assert (near2[d2 <= 0] <= radius + 2 * infl2 + gap).all()


@pytest.mark.parametrize("label", ["swept", "center"])
def test_an_obstacle_pixel_within_the_labels_reach_occupies_the_cell(busy_scenes, label):
    """Soundness against the labels themselves: a pixel is an obstacle when its centre is in one,
    so an obstacle pixel with d <= 0 (ring 0) lies within the finest check's inflated link:
    cspace.sweep marks that cell occupied. The lift alone then misses few occupied cells."""
    bins = 18
    lift = _lift(bins, label=label)
    ring0 = RINGS.index(0.0)
    for s in busy_scenes:
        occ = torch.from_numpy(cspace.sweep(s, bins, label).astype(bool))
        image = torch.from_numpy(render.raster_workspace(s)).float()[None, None]
        with torch.no_grad():
            f = lift(image)[0]
        hit = (f[ring0] > 0.5) | (f[LINK_CHANNELS + ring0] > 0.5)
        assert not (hit & ~occ).any()
        assert (hit & occ).sum() >= 0.7 * occ.sum()


def test_lift_is_local():
    """A cell's features depend only on the pixels in its lists (d <= the widest ring): any
    change elsewhere leaves them unchanged; one obstacle pixel with d <= 0 changes them."""
    rng = np.random.default_rng(3)
    bins, i, j = 18, 4, 11
    lift = _lift(bins)
    d1, d2 = _cell_distances(bins, i, j)
    listed = torch.from_numpy(np.isfinite(d1) | np.isfinite(d2))
    base = _blobs(rng, 1)
    noise = torch.from_numpy(rng.random((S, S)) < 0.5).float()
    far_changed = torch.where(listed, base[0, 0], noise)[None, None]
    assert (far_changed != base).sum() > 1000
    with torch.no_grad():
        f0, f1 = lift(base), lift(far_changed)
    torch.testing.assert_close(f1[:, :, i, j], f0[:, :, i, j], rtol=0, atol=0)
    assert (f1 != f0).any()  # other cells did see the change
    blank = torch.zeros(1, 1, S, S)
    row, col = np.unravel_index(np.argmin(np.where(np.isfinite(d1), np.inf, d2)), d2.shape)
    assert d2[row, col] <= 0  # a pixel only link 2 of this cell reaches
    one = blank.clone()
    one[0, 0, row, col] = 1
    with torch.no_grad():
        g0, g1 = lift(blank)[0, :, i, j], lift(one)[0, :, i, j]
    assert (g1[:LINK_CHANNELS] == g0[:LINK_CHANNELS]).all()  # link 1 does not reach it
    assert (g1[LINK_CHANNELS:2 * LINK_CHANNELS] != g0[LINK_CHANNELS:2 * LINK_CHANNELS]).all()


def test_subpixel_clearance_is_the_min_of_distance_plus_signed_distance():
    """`subpixel` adds per link min over the cell's pixels of d + s; at initialisation s is the
    raster's +-0.5 px, so one obstacle pixel at distance d0 gives d0 - 0.5 (clamped) where it is
    the nearest candidate, and the CNN's correction then trains from the mapper's loss."""
    bins, i, j = 18, 4, 11
    d1, d2 = _cell_distances(bins, i, j)
    row, col = np.unravel_index(np.argmin(np.where(np.isfinite(d1), np.inf, d2)), d2.shape)
    image = torch.zeros(1, 1, S, S)
    image[0, 0, row, col] = 1
    m = build_mapper(bins, "unet", subpixel=4, **_TINY["unet"])
    signed = m.signed(image)
    assert torch.equal(signed, 0.5 - image)  # the correction starts at zero
    f = m.lift(image, signed)[0, :, i, j]
    assert f.shape[0] == LIFT_CHANNELS + 2
    reach1, reach2 = f[LINK_CHANNELS], f[2 * LINK_CHANNELS + 1]
    expect2 = min(d2[row, col] - 0.5, float(np.nanmin(np.where(np.isfinite(d2), d2, np.nan))) + 0.5)
    assert reach2.item() == pytest.approx(max(expect2, -(RINGS[-1] + 0.5)), abs=1e-5)
    expect1 = float(np.nanmin(np.where(np.isfinite(d1), d1, np.nan))) + 0.5  # all free for link 1
    assert reach1.item() == pytest.approx(min(expect1, RINGS[-1] + 0.5), abs=1e-5)
    assert torch.equal(f[:LINK_CHANNELS], m.lift(image)[0, :LINK_CHANNELS, i, j])
    m(_blobs(np.random.default_rng(0))).mean().backward()
    assert m.signed.net[-1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="subpixel must be >= 0, got -1"):
        build_mapper(bins, "unet", subpixel=-1)
    assert build_mapper(bins, "unet").signed is None  # off by default: older runs load


def test_reach_is_the_min_over_both_links_and_its_loss_reads_it_as_a_logit():
    """forward(with_aux=True) returns the stage's s and, per cell, the smaller of the two links'
    min of d + s (the lift's decision: occupied iff <= 0); reach_loss is the BCE of
    sigmoid(-reach / REACH_TAU), by hand."""
    bins = 18
    m = build_mapper(bins, "unet", subpixel=4, **_TINY["unet"])
    image = _blobs(np.random.default_rng(1))
    logits, aux = m(image, with_aux=True)
    assert torch.equal(logits, m(image))
    assert torch.equal(aux["signed"], m.signed(image))
    f = m.lift(image, aux["signed"])
    want = torch.minimum(f[:, LINK_CHANNELS], f[:, 2 * LINK_CHANNELS + 1])[:, None]
    assert aux["reach"].shape == (len(image), 1, bins, bins)
    assert torch.equal(aux["reach"], want)
    with pytest.raises(ValueError, match="with_aux needs the sub-pixel stage"):
        build_mapper(bins, "unet", **_TINY["unet"])(image, with_aux=True)

    reach = torch.tensor([[[[0.0, -REACH_TAU], [REACH_TAU, 2.0]]]])
    occ = torch.tensor([[[[1.0, 1.0], [0.0, 1.0]]]])
    p = torch.sigmoid(torch.tensor([0.0, 1.0, -1.0, -2.0 / REACH_TAU]))  # P(occupied) per cell
    by_hand = -(torch.log(p[0]) + torch.log(p[1]) + torch.log(1 - p[2]) + torch.log(p[3])) / 4
    assert reach_loss(reach, occ).item() == pytest.approx(by_hand.item(), rel=1e-6)


@pytest.mark.parametrize("depth, field", [(1, 5), (2, 9), (3, 17), (4, 33)])
def test_subpixel_depth_sets_the_stages_receptive_field(depth, field):
    """One pixel changes the stage's output over exactly a field x field square around it; depth
    2 is the stage of the runs trained before the option (the same layers, so they load)."""
    torch.manual_seed(0)
    m = build_mapper(18, "unet", subpixel=8, subpixel_depth=depth, **_TINY["unet"])
    torch.nn.init.normal_(m.signed.net[-1].weight)  # the correction's head starts at zero
    blank = torch.zeros(1, 1, S, S)
    dot = blank.clone()
    dot[0, 0, S // 2, S // 2] = 1
    with torch.no_grad():
        changed = ((m.signed.net(dot) - m.signed.net(blank)).abs() > 0)[0, 0]  # the correction
    rows, cols = changed.nonzero().T
    assert (int(rows.max() - rows.min()) + 1, int(cols.max() - cols.min()) + 1) == (field, field)
    if depth == 2:
        assert sorted(m.signed.state_dict()) == [f"net.{i}.{p}" for i in (0, 2, 4, 6)
                                                 for p in ("bias", "weight")]
    with pytest.raises(ValueError, match="subpixel_depth must be >= 1, got 0"):
        build_mapper(18, "unet", subpixel=8, subpixel_depth=0)


@pytest.mark.parametrize("blocks, field", [(1, 7), (3, 17), (7, 61)])
def test_subpixel_blocks_set_the_residual_stages_receptive_field(blocks, field):
    """The residual stage: a pixel's correction reads exactly a field x field square around it
    (radius 1 for the stem, then dilation + 1 per block); it starts at the raster's +-0.5."""
    assert block_dilations(7) == [1, 2, 4, 8, 4, 2, 1] and block_dilations(4) == [1, 2, 2, 1]
    torch.manual_seed(0)
    m = build_mapper(18, "unet", subpixel=8, subpixel_blocks=blocks, **_TINY["unet"])
    image = torch.rand(1, 1, S, S, requires_grad=True)
    assert torch.equal(m.signed(image), 0.5 - image)  # the head starts at zero
    with torch.no_grad():
        for w in m.signed.parameters():  # positive: no ReLU hides a path, no two paths cancel
            w.abs_().add_(0.01)
    m.signed.net(image)[0, 0, S // 2, S // 2].backward()  # the gradient: no float cancellation
    rows, cols = (image.grad[0, 0] > 0).nonzero().T
    assert (int(rows.max() - rows.min()) + 1, int(cols.max() - cols.min()) + 1) == (field, field)
    for bad, match in (({"subpixel": 8, "subpixel_depth": 3}, "give one of them"),
                       ({"subpixel": 0}, "needs the sub-pixel stage"),
                       ({"subpixel": 8, "subpixel_blocks": -1}, "must be >= 0, got -1")):
        with pytest.raises(ValueError, match=match):
            build_mapper(18, "unet", **{"subpixel_blocks": 7, **bad})


@pytest.mark.parametrize("bins, quarter_turns", [(36, 1), (36, 2), (18, 2)])
def test_rotating_the_image_rolls_the_lift_along_theta1(bins, quarter_turns):
    """The base is the image centre: torch.rot90(k=1) turns the picture +90° (counter-clockwise,
    row 0 = +y), so the arm at θ1 + 90° sees what it saw at θ1: the features roll by +n/4 along
    θ1."""
    image = _blobs(np.random.default_rng(4), 2)
    lift = _lift(bins)
    shift = bins * quarter_turns // 4
    with torch.no_grad():
        f = lift(image)
        g = lift(torch.rot90(image, quarter_turns, dims=(-2, -1)))
    torch.testing.assert_close(g, f.roll(shift, -2), atol=1e-5, rtol=0)
    if quarter_turns == 1:  # the direction matters
        assert (g - f.roll(-shift, -2)).abs().max() > 0.1


@pytest.mark.parametrize("bins, quarter_turns", [(36, 1), (18, 2)])
def test_kinematic_mapper_is_rotation_equivariant_at_initialisation(bins, quarter_turns):
    torch.manual_seed(0)
    m = build_mapper(bins, "unet").eval()
    image = _blobs(np.random.default_rng(5), 2)
    with torch.no_grad():
        y = m(image)
        y_rot = m(torch.rot90(image, quarter_turns, dims=(-2, -1)))
    torch.testing.assert_close(y_rot, y.roll(bins * quarter_turns // 4, -2), atol=1e-4, rtol=1e-4)
    assert (y_rot - y).abs().max() > 1e-3  # the rotation did change the logits


def test_bench_mapper_writes_a_row_per_mapper_and_size(tmp_path, capsys):
    import json

    from arm_idp.bench import mapper as bench_mapper

    path = tmp_path / "b.json"
    argv = ["--mappers", "unet-image", "unet", "--bins", "8", "--batch-size", "2", "--repeats", "1",
            "--warmup", "0", "--device", "cpu", "--json", str(path)]
    assert bench_mapper.main(argv) == 0
    rows = json.loads(path.read_text())["rows"]
    assert [(r["mapper"], r["bins"]) for r in rows] == [("unet-image", 8), ("unet", 8)]
    for r in rows:
        assert r["params"] == sum(p.numel() for p in build_mapper(8, r["mapper"]).parameters())
        assert r["fwd_ms"] > 0 and r["bwd_ms"] > 0
    assert "unet" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        bench_mapper.main(["--mappers", "nope"])
    assert e.value.code == 2
    assert "choose from ['resfc', 'unet', 'unet-image']" in capsys.readouterr().err


def test_a_mapper_stored_under_an_earlier_name_loads_under_its_name_today():
    """"unet" named resfc first, then the image-space U-Net; "kinematic" is today's unet."""
    from arm_idp.nets.mapper import stored_name

    old = build_mapper(18, "resfc", **_TINY["resfc"])
    config = {k: v for k, v in old.config.items() if k != "image_size"}  # as those runs stored it
    name = stored_name("unet", config)
    assert name == "resfc"
    build_mapper(18, name, **config).load_state_dict(old.state_dict())
    image = build_mapper(18, "unet-image", **_TINY["unet-image"])
    assert stored_name("unet", image.config) == "unet-image"
    build_mapper(18, "unet-image", **image.config).load_state_dict(image.state_dict())
    lifted = build_mapper(18, "kinematic", **_TINY["unet"])  # the alias a user may still type
    assert lifted.name == "unet" and stored_name("kinematic", lifted.config) == "unet"
    assert stored_name("unet", lifted.config) == "unet"
    for name in ("unet-image", "resfc", "unet"):
        assert stored_name(name, build_mapper(18, name).config) == name


def test_a_mapper_whose_design_changed_is_refused_in_one_line():
    """A lifted-U-Net run stored before the lift reproduced the labels (its config has `lattice`)
    says what it is and what to do, not a TypeError traceback."""
    from arm_idp import runs

    m = build_mapper(18, "unet", **_TINY["unet"])
    ckpt = {"mapper": m.state_dict(), "mapper_name": "kinematic", "planner_bins": 18,
            "mapper_config": {**m.config, "lattice": 3, "points": 24, "dilate": 1}}
    with pytest.raises(runs.RunError, match=r"unet mapper .* does not build .*lattice.*: "
                                            r"retrain it$"):
        runs.build_mapper_from(ckpt)
    ckpt["mapper_config"] = m.config
    assert runs.build_mapper_from(ckpt).config == m.config
