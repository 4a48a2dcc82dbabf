"""arm_idp.figures: curves.png reads at a glance (labels, integer epochs, stages, no hidden twin)."""
import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from arm_idp import figures  # noqa: E402


def _rows():
    """Three stages as train writes them; in the planner stage train/loss == train/planner_loss."""
    rows = []
    for epoch in range(1, 8):
        stage = "mapper" if epoch <= 2 else "planner" if epoch <= 4 else "joint"
        rows.append({"epoch": epoch, "stage": stage, "train/loss": 1 / epoch,
                     "train/planner_loss": None if stage == "mapper" else 1 / epoch,
                     "val/success": 0.1 * epoch, "val/optimal": 0.05 * epoch,
                     "train/fwd_iters": 10 + epoch})
    return rows


def test_curves_have_labels_integer_epochs_and_named_stages():
    fig = figures.curves_figure(_rows())
    for ax in fig.axes:
        assert ax.get_ylabel() and ax.get_xlabel() == "epoch"
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert ticks and all(float(t).is_integer() for t in ticks), ticks
        assert {"mapper", "planner", "joint"} <= {t.get_text() for t in ax.texts}


def test_validation_in_percent_and_twins_visible():
    fig = figures.curves_figure(_rows())
    loss_ax, val_ax = fig.axes[0], fig.axes[1]
    success = next(line for line in val_ax.get_lines() if line.get_label() == "val/success")
    assert np.nanmax(success.get_ydata()) == 70.0 and val_ax.get_ylim()[1] > 100
    twins = {line.get_label(): line for line in loss_ax.get_lines()}
    loss, planner = twins["train/loss"], twins["train/planner_loss"]
    # identical data in the planner stage: the two must differ in style, or one hides the other
    assert (loss.get_linestyle(), loss.get_linewidth()) != (planner.get_linestyle(),
                                                            planner.get_linewidth())


def test_plot_curves_writes_a_png(tmp_path):
    figures.plot_curves(_rows(), tmp_path / "curves.png")
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"


# ---------------------------------------------------------------- scenes.png

def _scene_run(n: int, seeds: tuple[int, ...]):
    """An untrained VIN run at n bins and ArmDataset-like samples of real scenes (centre label)."""
    from pathlib import Path

    import torch

    from arm_idp.nets.planners import build_planner
    from arm_idp.runs import Run
    from arm_idp.world import cspace, expert, render, scene

    planner = build_planner("vin", n, hidden=6, l_q=5, k=8).eval()
    run = Run(planner, None, {}, {}, Path("."), torch.device("cpu"))
    samples = []
    for seed in seeds:
        s = scene.sample_scene(seed)
        occ = cspace.sweep(s, n, "center")
        start, goal, dist, opt = expert.sample_task(occ, np.random.default_rng(seed))
        goal_map = np.zeros((1, n, n), np.float32)
        goal_map[0, goal[0], goal[1]] = 1.0
        samples.append({
            "occupancy": torch.from_numpy(occ.astype(np.float32)[None]),
            "goal_map": torch.from_numpy(goal_map), "goal": torch.from_numpy(goal.astype(np.int64)),
            "start": torch.from_numpy(start.astype(np.int64)),
            "dist": torch.from_numpy(dist.astype(np.int64)),
            "opt_actions": torch.from_numpy(opt.astype(np.int64)),
            "workspace": torch.from_numpy(render.raster_workspace(s).astype(np.float32)[None])})
    return run, samples


def _panel(fig, title_start: str):
    return [ax for ax in fig.axes if ax.get_title().startswith(title_start)]


@pytest.mark.parametrize("n", [18, 36])
def test_scenes_figure_panels(n, tmp_path):
    """Colour bars on the probability and value panels, θ1/θ2 axis labels on the C-space panels,
    start/goal/path/obstacle in palette's role colours, and a readable policy: every free cell
    coloured by its greedy action (legend: one distinct colour per action), with an arrow per
    free cell up to 18 bins and none above (a 36-bin arrow is a dot)."""
    from arm_idp import palette
    from arm_idp.evaluation import predict
    from arm_idp.world.policy import ACTION_DELTAS

    run, samples = _scene_run(n, (2, 5))
    fig = figures.scenes_figure(run, samples, [0, 1])
    role = {name: palette.rgba(getattr(palette, name.upper()))
            for name in ("start", "goal", "path", "obstacle")}
    legend = {h.get_label(): h for h in fig.legends[0].legend_handles}
    for name, colour in role.items():
        got = legend[name].get_facecolor() if name == "obstacle" else legend[name].get_color()
        assert tuple(got) == colour, name
    action_colours = [tuple(legend[k].get_facecolor()[:3]) for k in legend if k.startswith("action")]
    assert len(set(action_colours)) == 4
    assert not set(action_colours) & {c[:3] for c in role.values()}

    assert all(len(_panel(fig, t)) == 2 for t in ("true C-space", "planner input", "value map",
                                                   "policy"))
    for row, (sample, prob, value, policy) in enumerate(zip(
            samples, _panel(fig, "planner input"), _panel(fig, "value map"), _panel(fig, "policy"))):
        for ax, label in ((prob, "P(occupied)"), (value, "value")):
            bar = ax.images[0].colorbar
            assert bar is not None and bar.ax.get_ylabel() == label
        start, goal = sample["start"].tolist(), sample["goal"].tolist()
        for ax in (*_panel(fig, "true C-space")[row:row + 1], prob, value, policy):
            assert "θ2" in ax.get_xlabel() and "θ1" in ax.get_ylabel()
        for ax in (_panel(fig, "true C-space")[row], value, policy):  # ends in role colours
            ends = {line.get_marker(): line for line in ax.get_lines()}
            assert tuple(ends["o"].get_color()) == role["start"]
            assert tuple(ends["*"].get_color()) == role["goal"]
            assert (ends["o"].get_xdata()[0], ends["o"].get_ydata()[0]) == (start[1], start[0])
            assert (ends["*"].get_xdata()[0], ends["*"].get_ydata()[0]) == (goal[1], goal[0])
        arms = [tuple(line.get_color()) for line in _panel(fig, f"scene {row}")[0].get_lines()]
        assert arms == [role["start"], role["goal"]]  # the arm at the start and at the goal

        actions = predict(run, sample)["actions"][0].numpy()
        occ = sample["occupancy"][0].numpy()
        free = occ < 0.5
        image = np.asarray(policy.images[0].get_array())
        np.testing.assert_allclose(image[free, :3], np.asarray(action_colours)[actions[free]])
        np.testing.assert_allclose(image[~free], np.broadcast_to(role["obstacle"], image[~free].shape))
        quivers = [c for c in policy.collections if c.__class__.__name__ == "Quiver"]
        if n <= 18:
            (q,) = quivers
            d = np.asarray(ACTION_DELTAS, float)[actions[free]]
            i, j = np.nonzero(free)
            np.testing.assert_array_equal(q.X, j)
            np.testing.assert_array_equal(q.Y, i)
            np.testing.assert_allclose(np.stack([q.V, q.U], 1), d * figures._ARROW_LEN)
        else:
            assert not quivers
    figures.plot_scenes(run, samples, [0], tmp_path / "scenes.png")
    assert (tmp_path / "scenes.png").read_bytes()[:4] == b"\x89PNG"
