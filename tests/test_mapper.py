"""Mapper: shapes for 18 and 36 bins, config round trip, the BCE falls on a tiny batch."""

import pytest
import torch
import torch.nn.functional as F

from arm_idp.mapper import MAPPERS, build_mapper

_TINY = dict(width=4, levels=3, hidden=32, grid=6, dec_channels=8, dec_blocks=1)


@pytest.mark.parametrize("bins", [18, 36])
def test_shapes(bins):
    m = build_mapper(bins, **_TINY)
    y = m(torch.rand(2, 1, 96, 96))
    assert y.shape == (2, 1, bins, bins) and y.dtype == torch.float32
    assert torch.isfinite(y).all()


def test_default_config_builds_and_round_trips():
    m = build_mapper(18)
    m2 = build_mapper(m.bins, m.name, **m.config)
    assert m2.config == m.config
    m2.load_state_dict(m.state_dict())  # same architecture, same parameter names
    x = torch.rand(1, 1, 96, 96)
    torch.testing.assert_close(m.eval()(x), m2.eval()(x))


def test_bad_config():
    with pytest.raises(TypeError):
        build_mapper(18, widht=4)
    with pytest.raises(ValueError, match="unet"):
        build_mapper(18, name="resnet")
    with pytest.raises(ValueError, match="bins"):
        build_mapper(3)
    assert sorted(MAPPERS) == ["unet"]


@pytest.mark.parametrize("key, value", [("width", "x"), ("dropout", "0.1"), ("levels", 2.0)])
def test_wrong_type_names_the_key_and_the_type(key, value):
    """A string from `--mapper-opt width=x` once failed deep inside as a str/int comparison."""
    wants = "a number" if key == "dropout" else "an integer"
    with pytest.raises(ValueError, match=rf"^mapper 'unet': {key} wants {wants}, got "):
        build_mapper(18, **{key: value})


def test_bce_falls_on_tiny_batch():
    torch.manual_seed(0)
    bins = 18
    m = build_mapper(bins, **_TINY)
    image = (torch.rand(4, 1, 96, 96) < 0.1).float()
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


def test_mapper_takes_the_image_size_it_was_built_for():
    m = build_mapper(8, **_TINY, image_size=64)
    assert m(torch.rand(2, 1, 64, 64)).shape == (2, 1, 8, 8) and m.config["image_size"] == 64
    message = r"mapper expects \(B, 1, 64, 64\) images, got \(2, 1, 96, 96\)"
    with pytest.raises(ValueError, match=message):
        m(torch.rand(2, 1, 96, 96))
    with pytest.raises(ValueError, match="shrinks a 12-pixel image"):
        build_mapper(8, **{**_TINY, "levels": 4}, image_size=12)


def test_default_image_size_is_the_renderers():
    """The mapper cannot import render (mujoco, a layer up), so this test keeps the two equal."""
    from arm_idp import render

    assert build_mapper(8).config["image_size"] == render.DEFAULT_SIZE
