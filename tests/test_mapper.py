"""Mappers: shapes at 18 and 36 bins, gradients to the image, circular heads, config round trip;
the kinematic lift against forward kinematics and SPEC §5, its locality and its exact symmetry."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from arm_idp import scene
from arm_idp.mapper import MAPPERS, build_mapper
from arm_idp.mapper.kinematic import KinematicConfig, KinematicLift, level_factors

S = 96
_TINY = {
    "unet": dict(width=4, levels=3),
    "kinematic": dict(width=4, levels=2, blocks=1, points=8),
    "resfc": dict(width=4, levels=3, hidden=32, grid=6, dec_channels=8, dec_blocks=1),
}


def _blobs(rng: np.random.Generator, b: int = 2, size: int = S) -> torch.Tensor:
    """(b, 1, size, size) binary images of a few random discs (obstacle-like, not noise)."""
    c = (np.arange(size) + 0.5) * 2 / size - 1
    x, y = np.meshgrid(c, -c)  # SPEC §5: row 0 is +y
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


def test_kinematic_gradient_comes_through_grid_sample_within_the_reach():
    """Without dilation the image reaches the logits only through grid_sample at lift points, all
    within the arm's reach: pixels outside it get no gradient, pixels under the arm do."""
    m = build_mapper(18, "kinematic", **{**_TINY["kinematic"], "dilate": 0})
    x = torch.rand(1, 1, S, S, requires_grad=True)
    m(x).sum().backward()
    c = (torch.arange(S) + 0.5) * 2 / S - 1
    radius = torch.hypot(c[None, :], c[:, None])  # pixel centre distance from the base
    reach = sum(scene.arm_xml_config().link_lengths) + 2 * math.sqrt(2) / S  # + one pixel
    grad = x.grad[0, 0].abs()
    assert grad[radius > reach].sum() == 0
    assert (grad[radius < reach] > 0).float().mean() > 0.5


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
    m = build_mapper(bins, "kinematic").eval()
    assert math.prod(level_factors(bins, m.cfg.levels)) == 9
    f = torch.rand(2, 8, bins, bins)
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
        build_mapper(18, "unet", hidden=32)
    with pytest.raises(ValueError, match="kinematic.*resfc.*unet"):
        build_mapper(18, name="resnet")
    with pytest.raises(ValueError, match="bins"):
        build_mapper(3)
    with pytest.raises(ValueError, match="resize"):
        build_mapper(18, "unet", resize="cubic")
    with pytest.raises(ValueError, match="points"):
        build_mapper(18, "kinematic", points=1)
    assert sorted(MAPPERS) == ["kinematic", "resfc", "unet"]


@pytest.mark.parametrize(
    "name, key, value",
    [("unet", "width", "x"), ("resfc", "dropout", "0.1"), ("kinematic", "levels", 2.0),
     ("unet", "norm", 1)],
)
def test_wrong_type_names_the_key_and_the_type(name, key, value):
    """A string from `--mapper-opt width=x` once failed deep inside as a str/int comparison."""
    wants = {"dropout": "a number", "norm": "true or false"}.get(key, "an integer")
    with pytest.raises(ValueError, match=rf"^mapper '{name}': {key} wants {wants}, got "):
        build_mapper(18, name, **{key: value})


@pytest.mark.parametrize("name", ["unet", "resfc"])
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
    """A target the lift determines (a link's max sample >= 0.5) is learnt in a few steps."""
    torch.manual_seed(0)
    m = build_mapper(18, "kinematic", **_TINY["kinematic"])
    image = _blobs(np.random.default_rng(0), 4)
    with torch.no_grad():
        f = m.lift(image)
    target = (torch.maximum(f[:, 0], f[:, 3]) >= 0.5).float()[:, None]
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


@pytest.mark.parametrize("name", ["unet", "resfc"])
def test_too_many_levels_for_the_image(name):
    with pytest.raises(ValueError, match="shrinks a 12-pixel image"):
        build_mapper(8, name, **{**_TINY[name], "levels": 4}, image_size=12)


def test_default_image_size_is_the_renderers():
    """The mapper cannot import render (mujoco, a layer up), so this test keeps the two equal."""
    from arm_idp import render

    for name in MAPPERS:
        assert build_mapper(8, name).config["image_size"] == render.DEFAULT_SIZE


# --- the kinematic lift ---------------------------------------------------------------------


def _lift(bins: int, **cfg) -> KinematicLift:
    return KinematicLift(bins, KinematicConfig(**cfg))


def _lattice_q(bins: int, r: int, i: int, j: int, k: int, l: int) -> np.ndarray:
    """The configuration (k, l) of the closed cell (i, j)'s r x r lattice, edges included."""
    d = 2 * np.pi / bins
    return np.array([(i + k / (r - 1)) * d, (j + l / (r - 1)) * d])


def _bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Image values at world points (..., 2) by SPEC §5 (pixel centres at x = −1 + (c+½)·2/S,
    y = 1 − (r+½)·2/S), bilinear between centres, zero outside."""
    size = image.shape[0]
    u = (xy[..., 0] + 1) * size / 2 - 0.5  # column coordinate, pixel centres at integers
    v = (1 - xy[..., 1]) * size / 2 - 0.5  # row coordinate
    c0, r0 = np.floor(u).astype(int), np.floor(v).astype(int)
    out = np.zeros(u.shape)
    for dr in (0, 1):
        for dc in (0, 1):
            r, c = r0 + dr, c0 + dc
            w = (1 - abs(u - c)) * (1 - abs(v - r))
            inside = (r >= 0) & (r < size) & (c >= 0) & (c < size)
            out += np.where(inside, w * image[r.clip(0, size - 1), c.clip(0, size - 1)], 0)
    return out


def test_lift_samples_the_image_where_forward_kinematics_puts_the_arm():
    """Each sample equals the SPEC §5 image value at the point scene.forward_kinematics gives
    (tested against MuJoCo): base to elbow for link 1, elbow to tip for link 2, ends included."""
    rng = np.random.default_rng(1)
    bins, r, p = 18, 3, 5
    lift = _lift(bins, lattice=r, points=p, dilate=0)
    image = rng.random((S, S)).astype(np.float32)
    with torch.no_grad():
        s1, s2 = lift.samples(torch.from_numpy(image)[None, None])
    t = np.linspace(0, 1, p)[:, None]
    for _ in range(20):
        i, j = rng.integers(bins, size=2)
        k, l = rng.integers(r, size=2)
        elbow, tip = scene.forward_kinematics(_lattice_q(bins, r, i, j, k, l))
        np.testing.assert_allclose(s1[0, i, k].numpy(), _bilinear(image, t * elbow), atol=1e-5)
        link2 = elbow + t * (tip - elbow)
        np.testing.assert_allclose(s2[0, i, j, k, l].numpy(), _bilinear(image, link2), atol=1e-5)


def _arm_mask(q: np.ndarray, size: int, margin: float) -> np.ndarray:
    """(size, size) bool: pixels whose SPEC §5 centre is within `margin` m of either link."""
    c = (np.arange(size) + 0.5) * 2 / size - 1
    centres = np.stack(np.meshgrid(c, -c), -1)  # (row, col, 2): row 0 is +y
    elbow, tip = scene.forward_kinematics(q)
    dist = np.full((size, size), np.inf)
    for a, b in ((np.zeros(2), elbow), (elbow, tip)):
        t = np.clip(((centres - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1)
        dist = np.minimum(dist, np.linalg.norm(centres - (a + t[..., None] * (b - a)), axis=-1))
    return dist <= margin


def test_lift_points_lie_on_the_rendered_arm():
    """The pixels grid_sample reads each point from (align_corners=False: -1, 1 are the outer
    edges) are pixels of the arm drawn at that configuration: within the capsule radius plus half
    a pixel diagonal of a link; the mirror image in y (the classic flip) is not."""
    rng = np.random.default_rng(2)
    bins, r, p = 36, 3, 16
    lift = _lift(bins, lattice=r, points=p)
    radius = scene.arm_xml_config().link_radius
    half_diag = math.sqrt(2) / S  # half of a 2/S pixel's diagonal

    def pixels(grid: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        g = grid.numpy()
        rows, cols = np.floor((g[..., 1] + 1) * S / 2), np.floor((g[..., 0] + 1) * S / 2)
        return rows.astype(int), cols.astype(int)

    g1 = lift.grid1.view(bins, r, p, 2)
    g2 = lift.grid2.view(bins, bins, r, r, p, 2)
    for _ in range(20):
        i, j = rng.integers(bins, size=2)
        k, l = rng.integers(r, size=2)
        q = _lattice_q(bins, r, i, j, k, l)
        if abs(math.sin(q[0] + q[1])) < 0.2 or abs(math.sin(q[0])) < 0.2:
            continue  # links near the x axis coincide with their mirror image
        mask = _arm_mask(q, S, radius + half_diag)
        mirror = _arm_mask(q * [-1, -1], S, radius + half_diag)
        for rows, cols in (pixels(g1[i, k]), pixels(g2[i, j, k, l])):
            assert mask[rows, cols].all()
            assert not mirror[rows, cols].all()


def test_lift_is_local():
    """A cell's features depend only on the image under its sweep: pixels farther than the
    dilation plus bilinear support (< 3 px) from the closed cell's sweep leave them unchanged;
    pixels under it change them."""
    rng = np.random.default_rng(3)
    bins, i, j = 18, 4, 11
    lift = _lift(bins, lattice=3, points=24, dilate=1)
    # dense sweep of the closed cell (finer than the lift: about one pixel at the tip)
    a = np.linspace(0, 1, 25)
    q = np.stack(np.meshgrid((i + a) * 2 * np.pi / bins, (j + a) * 2 * np.pi / bins), -1)
    elbow, tip = scene.forward_kinematics(q.reshape(-1, 2))
    t = np.linspace(0, 1, 60)[:, None, None]
    sweep = np.concatenate([(t * elbow).reshape(-1, 2), (elbow + t * (tip - elbow)).reshape(-1, 2)])
    # the pixels of the sweep (points < 1 px apart, SPEC §5), widened by 4 px > dilation 1 +
    # bilinear support 1 + the sweep's gaps
    hit = torch.zeros(1, 1, S, S)
    hit[0, 0, ((1 - sweep[:, 1]) * S / 2).astype(int), ((sweep[:, 0] + 1) * S / 2).astype(int)] = 1
    near = F.max_pool2d(hit, 9, 1, 4)[0, 0].bool().numpy()
    base = _blobs(rng, 1)
    noise = torch.from_numpy(rng.random((S, S)) < 0.5).float()
    far_changed = torch.where(torch.from_numpy(near), base[0, 0], noise)[None, None]
    assert (far_changed != base).sum() > 1000
    with torch.no_grad():
        f0, f1 = lift(base), lift(far_changed)
    torch.testing.assert_close(f1[:, :, i, j], f0[:, :, i, j], rtol=0, atol=0)
    assert (f1 != f0).any()  # other cells did see the change
    # one pixel at the tip of the cell's lower-left lattice configuration changes it
    _, tip0 = scene.forward_kinematics(_lattice_q(bins, 3, i, j, 0, 0))
    row, col = int((1 - tip0[1]) * S / 2), int((tip0[0] + 1) * S / 2)
    under = base.clone()
    under[0, 0, row, col] = 1 - under[0, 0, row, col]
    with torch.no_grad():
        assert (lift(under)[:, 3:6, i, j] != f0[:, 3:6, i, j]).all()  # link 2's features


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
    m = build_mapper(bins, "kinematic").eval()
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
    argv = ["--mappers", "unet", "kinematic", "--bins", "8", "--batch-size", "2", "--repeats", "1",
            "--warmup", "0", "--device", "cpu", "--json", str(path)]
    assert bench_mapper.main(argv) == 0
    rows = json.loads(path.read_text())["rows"]
    assert [(r["mapper"], r["bins"]) for r in rows] == [("unet", 8), ("kinematic", 8)]
    for r in rows:
        assert r["params"] == sum(p.numel() for p in build_mapper(8, r["mapper"]).parameters())
        assert r["fwd_ms"] > 0 and r["bwd_ms"] > 0
    assert "kinematic" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        bench_mapper.main(["--mappers", "nope"])
    assert e.value.code == 2
    assert "choose from ['kinematic', 'resfc', 'unet']" in capsys.readouterr().err


def test_a_unet_stored_before_issue_10_loads_as_resfc():
    from arm_idp.mapper import stored_name

    old = build_mapper(18, "resfc", **_TINY["resfc"])
    config = {k: v for k, v in old.config.items() if k != "image_size"}  # as those runs stored it
    name = stored_name("unet", config)
    assert name == "resfc" and stored_name("unet", build_mapper(18, "unet").config) == "unet"
    build_mapper(18, name, **config).load_state_dict(old.state_dict())
