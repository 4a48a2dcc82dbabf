"""arm_idp.figures: curves.png reads at a glance (labels, integer epochs, stages, no hidden twin)."""
import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402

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
