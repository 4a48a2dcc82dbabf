"""bench limit: the Bayes limit of a mapper's IoU from the image (arm_idp/bench/limit.py)."""
import json

import numpy as np
import pytest

from arm_idp.bench import limit
from arm_idp.world import cspace, posterior
from arm_idp.world.render import raster_workspace
from arm_idp.world.scene import IMAGE_SIZE, Scene, sample_scene_slots


@pytest.fixture(scope="module")
def drawn() -> list:
    return [sample_scene_slots(seed) for seed in range(300)]


def test_block_raster_is_the_datasets_raster(drawn):
    raster = posterior.Raster(IMAGE_SIZE)
    for scene, _ in drawn[:60]:
        np.testing.assert_array_equal(raster.image(scene.obstacles),
                                      raster_workspace(scene).astype(bool))


def test_generated_loops_lie_in_the_support_and_a_changed_order_does_not(drawn):
    fraction = drawn[0][0].config.vertex_radius_fraction
    loops = [(loop, slot) for scene, slots in drawn for loop, slot in zip(scene.obstacles, slots)]
    assert len(loops) > 500
    assert all(posterior.in_support(loop, slot, fraction) for loop, slot in loops)
    loop, slot = loops[0]
    assert not posterior.in_support(loop[::-1], slot, fraction)  # clockwise: not a sorted draw
    centre = np.asarray(slot.centre)
    rmax = np.hypot(*(loop - centre).T).max()
    grown = centre + (loop - centre) * (1.01 * slot.size / rmax)  # one vertex past the size
    assert not posterior.in_support(grown, slot, fraction)


def test_every_draw_renders_the_same_image_and_the_chain_moves(drawn):
    scene, slots = next((s, sl) for s, sl in drawn if len(s.obstacles) >= 2)
    raster = posterior.Raster(IMAGE_SIZE)
    draws, rate = posterior.sample_consistent(scene, slots, raster, np.random.default_rng(0),
                                          draws=5, thin=3, step=0.4)
    assert len(draws) == 5 and 0.05 < rate < 0.9
    image = raster_workspace(scene)
    fraction = scene.config.vertex_radius_fraction
    for loops in draws:
        np.testing.assert_array_equal(raster_workspace(Scene(loops, scene.config)), image)
        assert all(posterior.in_support(loop, slot, fraction) for loop, slot in zip(loops, slots))
    moved = max(np.abs(a - b).max() for a, b in zip(draws[-1], scene.obstacles))
    assert moved > 0.1 * raster.px  # not stuck at the true polygons


class _BlindRaster(posterior.Raster):
    """A raster that sees nothing: every move keeps the (empty) image, so the chain is left with
    the prior and the support alone."""

    def loop_mask(self, loop, rows, cols):
        return np.zeros((len(rows), len(cols)), bool)


def test_the_chain_samples_the_prior_uniform_in_radius(drawn):
    """With the image constraint out of the way the chain's stationary law is the generator's
    prior: radius uniform in vertex_radius_fraction x slot size (a density 1/r in the plane, which
    the Metropolis ratio r_old / r_new makes of a Gaussian step). Without the ratio the radius has
    density ∝ r (mean 0.59 of the normalised range here), flipped ∝ r² (0.66); uniform is 0.5."""
    scene, slots = min(drawn[:40], key=lambda d: (not d[0].obstacles, len(d[0].obstacles)))
    f0, f1 = scene.config.vertex_radius_fraction
    draws, _ = posterior.sample_consistent(scene, slots, _BlindRaster(IMAGE_SIZE),
                                       np.random.default_rng(0), draws=2000, thin=1, step=6.0)
    u = np.concatenate([(np.hypot(*(loop - np.asarray(slot.centre)).T) / slot.size - f0)
                        / (f1 - f0) for loops in draws[50:] for loop, slot in zip(loops, slots)])
    assert len(u) > 5000 and 0 <= u.min() and u.max() <= 1
    assert abs(u.mean() - 0.5) < 0.04, u.mean()


def test_bayes_iou_by_hand():
    # p = 1, 1, 0.5, 0: "p >= t" for t <= 0.5 predicts three cells: TP 2.5 over a union of 3;
    # for t > 0.5 two: TP 2 over 1 + 1 + 0.5 = 2.5. The best is 2.5 / 3, at t up to 0.5.
    iou, t = posterior.bayes_iou(np.array([1.0, 1.0, 0.5, 0.0]))
    assert iou == pytest.approx(2.5 / 3) and t == pytest.approx(0.5)
    assert posterior.bayes_iou(np.array([1.0, 0.0, 1.0]))[0] == 1.0  # a determined C-space


def test_cli_table_and_json(tmp_path, capsys):
    out = tmp_path / "l.json"
    assert limit.main(["--scenes", "2", "--draws", "3", "--thin", "1", "--bins", "8",
                       "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| n | Bayes IoU limit |" in text and text.count("\n| 8 |") == 1
    (row,) = json.loads(out.read_text())["rows"]
    assert row["bins"] == 8 and 0.5 < row["bayes_iou"] <= 1 and 0 <= row["varying_share"] <= 1


@pytest.mark.parametrize("argv, message", [
    (["--thin", "0"], "--thin must be >= 1, got 0"),
    (["--step", "-1"], "--step must be a positive number of pixels, got -1.0"),
    (["--label", "nope"], "unknown label 'nope'"),
    (["--bins", "2"], "bins must be >= "),
])
def test_bad_input_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        limit.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_draws_are_labelled_by_cspace_sweep_with_the_label_asked(monkeypatch):
    calls = []
    real = cspace.sweep

    def spy(scene, bins, label="swept", config=None):
        calls.append((bins, label))
        return real(scene, bins, label, config)

    monkeypatch.setattr(limit.cspace, "sweep", spy)
    limit.run(limit.LimitConfig(scenes=1, draws=2, thin=1, bins=(8,), label="center"), False)
    assert calls.count((8, "center")) >= 1 + 2  # the scene's own check, then each draw
    assert all(label == "center" for _, label in calls)


def test_without_slots_the_chain_keeps_the_image_and_has_no_support(drawn):
    """slots=None (polygons fitted to an image, experiments/probes/polygon_fit.py): every draw
    still renders the same image, and with the image out of the way every move is accepted (a
    uniform prior in the plane, no support test)."""
    scene, _ = next((s, sl) for s, sl in drawn if len(s.obstacles) >= 2)
    raster = posterior.Raster(IMAGE_SIZE)
    draws, rate = posterior.sample_consistent(scene, None, raster, np.random.default_rng(0),
                                          draws=4, thin=3, step=0.4)
    assert len(draws) == 4 and 0.05 < rate < 1
    for loops in draws:
        np.testing.assert_array_equal(raster_workspace(Scene(loops, scene.config)),
                                      raster_workspace(scene))
    _, blind_rate = posterior.sample_consistent(scene, None, _BlindRaster(IMAGE_SIZE),
                                            np.random.default_rng(0), draws=2, thin=1, step=6.0)
    assert blind_rate == 1.0
