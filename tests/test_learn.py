"""arm_idp.learn below the CLI: one epoch of each stage (the joint step, the sub-pixel loss,
divergence, the penalty), the RNG state, and the schedules' phases."""

import dataclasses
import random

import h5py
import numpy as np
import pytest
import torch
from tiny_runs import _MAPPER, _RESFC, BINS, _oscillating

from arm_idp import learn
from arm_idp.dataset import ArmDataset
from arm_idp.nets.mapper import build_mapper


def _tiny_modules(planner="id-vin", **planner_cfg):
    from arm_idp.nets.mapper import build_mapper
    from arm_idp.nets.planners import build_planner

    torch.manual_seed(0)
    cfg = dict(k=8, hidden=4, **({"l_h": 4} if "gppn" in planner else {"l_q": 4}))
    mapper_cfg = learn.parse_opts(tuple(_MAPPER[3:]), "--mapper-opt")
    mapper = build_mapper(name=_RESFC, bins=BINS, **mapper_cfg)
    return build_planner(planner, BINS, **{**cfg, **planner_cfg}), mapper


def _loader(data, n=8, batch=4, image=False):
    ds = torch.utils.data.Subset(ArmDataset(data, "train", BINS, with_image=image), range(n))
    return torch.utils.data.DataLoader(ds, batch_size=batch)


def _epoch(cfg, stage, planner, mapper, loader, lr=1e-2):
    params = list(planner.parameters()) + (list(mapper.parameters()) if mapper else [])
    opt = torch.optim.SGD(params, lr=lr)
    return learn.train_epoch(cfg, stage, 0, 0, planner, mapper, loader, opt, learn.Dist(), 1)


def test_joint_step_feeds_the_planner_sigmoid_of_the_mappers_logits(data):
    """Hooks on the real modules during joint training steps: the planner's input is exactly
    sigmoid(mapper logits) of the same batch (not the true C-space, not the raw logits)."""
    planner, mapper = _tiny_modules()
    seen = {"mapper": [], "planner": [], "occupancy": []}
    mapper.register_forward_hook(lambda m, args, out: seen["mapper"].append(out.detach()))
    planner.register_forward_pre_hook(lambda m, args: seen["planner"].append(args[0].detach()))
    cfg = learn.TrainConfig(data=str(data), bins=BINS, mapper=_RESFC, jac_weight=0.0)
    loader = _loader(data, image=True)
    for batch in loader:
        seen["occupancy"].append(batch["occupancy"])
    stats, step = _epoch(cfg, "joint", planner, mapper, loader)
    assert step == 2 and len(seen["planner"]) == len(seen["mapper"]) == 2
    for logits, occ_in, occ in zip(seen["mapper"], seen["planner"], seen["occupancy"]):
        torch.testing.assert_close(occ_in, torch.sigmoid(logits), rtol=0, atol=0)
        assert not torch.equal(occ_in, occ)
    assert stats["mapper_bce"] > 0 and stats["planner_loss"] > 0


def _subpixel_mapper():
    torch.manual_seed(0)
    return build_mapper(name="unet", bins=BINS, subpixel=16, width=4, levels=2, blocks=1)


def _train_mapper_stage(cfg, mapper, ds, epochs=10):
    """`epochs` mapper-stage epochs of Adam on ds's first 8 samples (2 steps each); the last
    epoch's stats and the (untouched) planner."""
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, range(8)), batch_size=4)
    planner, _ = _tiny_modules()
    opt = torch.optim.Adam(mapper.parameters())
    for epoch in range(epochs):
        stats, _ = learn.train_epoch(cfg, "mapper", epoch, 0, planner, mapper, loader, opt,
                                        learn.Dist(), epochs)
    return stats, planner


def test_sdf_weight_trains_the_subpixel_stage_toward_the_polygons_signed_distance(data):
    """sdf_weight: the batch carries the stored polygons' signed distance, and the mapper stage's
    L1 loss on the sub-pixel stage pulls its estimate toward it."""
    from arm_idp.nets.mapper.kinematic import SDF_REACH, signed_distance_loss
    from arm_idp.world.scene import Scene, signed_distance_px

    ds = ArmDataset(data, "train", BINS, with_image=True, sdf_cap=SDF_REACH)
    batch = torch.utils.data.default_collate([ds[i] for i in range(8)])
    with h5py.File(data) as f:
        obstacles, counts = f["train/obstacles"][:8], f["train/n_obstacles"][:8]
    for i in range(8):
        scene = Scene.from_padded(obstacles[i], counts[i])
        want = signed_distance_px(scene.obstacles, batch["workspace"][i, 0].numpy(), SDF_REACH)
        np.testing.assert_allclose(batch["sdf"][i, 0].numpy(), want, atol=1e-5)
        inside = batch["workspace"][i, 0] > 0.5
        sdf = batch["sdf"][i, 0]
        assert bool((sdf[inside] <= 0).all() and (sdf[~inside] >= 0).all())

    mapper = _subpixel_mapper()

    def sdf_error():
        with torch.no_grad():
            return float(signed_distance_loss(mapper.signed(batch["workspace"]), batch["sdf"]))

    before = sdf_error()
    cfg = learn.TrainConfig(data=str(data), bins=BINS, mapper="unet", sdf_weight=1.0,
                               lr=1e-2)  # train_epoch sets each step's rate from the config
    stats, planner = _train_mapper_stage(cfg, mapper, ds)
    assert stats["mapper_sdf"] > 0 and stats["loss"] > stats["mapper_bce"]
    assert sdf_error() < 0.8 * before  # `before`: the raster's +-0.5 px, far off 2 px out
    plain = learn.TrainConfig(data=str(data), bins=BINS, mapper="unet")
    stats, _ = _epoch(plain, "mapper", planner, mapper, _loader(data, image=True))
    assert "mapper_sdf" not in stats


def test_the_joint_stage_trains_planner_and_mapper_on_both_losses(data):
    planner, mapper = _tiny_modules("id-vin", jac_samples=1)
    before = {k: v.clone() for k, v in planner.state_dict().items()}
    mapper_before = {k: v.clone() for k, v in mapper.state_dict().items()}
    cfg = learn.TrainConfig(data=str(data), bins=BINS, mapper=_RESFC, jac_weight=0.5)
    stats, _ = _epoch(cfg, "joint", planner, mapper, _loader(data, image=True))
    assert not all(torch.equal(v, planner.state_dict()[k]) for k, v in before.items())
    assert not all(torch.equal(v, mapper.state_dict()[k]) for k, v in mapper_before.items())
    assert stats["jac_penalty"] > 0 and stats["mapper_bce"] > 0


def test_diverging_solve_stops_at_the_default_threshold(data):
    cfg = learn.TrainConfig(data=str(data), bins=BINS, jac_weight=0.0)
    planner, _ = _tiny_modules("id-convgppn", k=30)
    stats, _ = _epoch(cfg, "planner", planner, None, _loader(data))  # healthy: no stop
    assert stats["fwd_residual"] < learn.config.DIVERGE_RESIDUAL
    with pytest.raises(learn.TrainingError,
                       match=r"forward solve diverged at epoch 1 step 1: 100% of the batch"):
        _epoch(cfg, "planner", _oscillating(planner), None, _loader(data))
    # the same oscillation unrolled is no divergence: an ADP planner needs no fixed point
    adp, _ = _tiny_modules("convgppn", k=30)
    adp.load_state_dict(planner.state_dict())
    _epoch(cfg, "planner", adp, None, _loader(data))


def test_jac_weight_adds_the_penalty_to_loss_and_gradient(data):
    """--jac-weight adds weight * Hutchinson ||J||_F² / dim at z* to the loss, and so changes the
    step (paper appendix: Jacobian regularisation)."""
    results = []
    for weight in (0.0, 10.0):
        planner, _ = _tiny_modules("id-vin", jac_samples=1)
        cfg = learn.TrainConfig(data=str(data), bins=BINS, jac_weight=weight)
        torch.manual_seed(1)
        stats, _ = _epoch(cfg, "planner", planner, None, _loader(data, n=4), lr=1.0)
        results.append((stats, [p.detach().clone() for p in planner.parameters()]))
    (plain, w_plain), (reg, w_reg) = results
    assert "jac_penalty" not in plain and reg["jac_penalty"] > 0
    assert reg["loss"] == pytest.approx(reg["planner_loss"] + 10.0 * reg["jac_penalty"])
    assert plain["loss"] == pytest.approx(plain["planner_loss"])
    assert any(not torch.equal(a, b) for a, b in zip(w_plain, w_reg))
    # the CLI asks the planner for a probe when --jac-weight is on
    kw = learn.planner_kwargs(learn.TrainConfig(jac_weight=0.1))
    assert kw["jac_samples"] == 1


def test_resume_hands_cuda_rng_states_back_on_the_cpu(monkeypatch):
    """A checkpoint read with map_location="cuda" holds GPU tensors;
    torch.cuda.set_rng_state_all needs CPU ByteTensors (checked without a GPU)."""

    class GpuState:  # what torch.load(map_location="cuda") makes of a saved state
        def __init__(self, state):
            self.state = state

        def cpu(self):
            return self.state

    handed = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", lambda states: handed.extend(states))
    saved = torch.get_rng_state()
    torch.rand(3)  # the generator moves on; set_rng_state must bring it back
    state = {"torch": GpuState(saved), "numpy": np.random.get_state(), "python": random.getstate(),
             "cuda": [GpuState(torch.zeros(16, dtype=torch.uint8))] * 2}
    learn.set_rng_state(state)
    assert torch.equal(torch.get_rng_state(), saved)  # the host state, handed as a CPU tensor
    assert len(handed) == 2
    assert all(isinstance(t, torch.Tensor) and t.device.type == "cpu" and t.dtype == torch.uint8
               for t in handed)


def test_the_lifted_unet_mapper_takes_the_files_label_unless_told():
    attrs = {"image_size": 96, "label": "center"}

    def kwargs(mapper, *opts):
        return learn.mapper_kwargs(learn.TrainConfig(mapper=mapper, mapper_opt=opts), attrs)

    assert kwargs("unet") == {"label": "center", "image_size": 96}
    assert kwargs("kinematic", "label=swept")["label"] == "swept"  # its earlier name
    assert "label" not in kwargs("unet-image")  # a mapper without the field gets none


def test_fixed_point_schedule_splits_the_planner_epochs_15_5_2():
    cfg = learn.TrainConfig(epochs=22, schedule="fixed-point")
    phases = [cfg.phase(e) for e in range(22)]
    assert phases == [(1.0, 1.0, 1, 1)] * 15 + [(0.2, 2.0, 1, 1)] * 5 + [(0.1, 2.0, 2, 1)] * 2
    assert cfg.stage_lr("planner", 0.9, 16) == pytest.approx(0.2 * cfg.lr)
    assert learn.TrainConfig(epochs=22, planner="vin").phase(21) == (1.0, 1.0, 1, 1)  # unrolled: constant
    # a workspace run: the planner stage (first) is split; the mapper and joint stages after
    # it keep the last phase's K and penalty; the fresh mapper trains at --lr, the joint stage
    # at the last phase's rate unless --joint-lr says (which is not scaled)
    ws = learn.TrainConfig(epochs=30, mapper="unet", mapper_epochs=4, planner_epochs=22,
                              schedule="fixed-point")
    assert [ws.stage(e) for e in (21, 22, 25, 26)] == ["planner", "mapper", "mapper", "joint"]
    assert [ws.phase(e)[2] for e in (0, 14, 15, 19, 20, 21, 22, 29)] == [1] * 4 + [2] * 4
    assert ws.stage_lr("mapper", 0.5, 23) == pytest.approx(ws.lr)
    assert ws.stage_lr("joint", 0.5, 29) == pytest.approx(0.1 * ws.lr)
    assert dataclasses.replace(ws, joint_lr=3e-4).stage_lr("joint", 0.5, 29) == pytest.approx(3e-4)
    # no planner stage (--init-planner): nothing to ramp, that planner tuned at its own K
    tuned = learn.TrainConfig(mapper="unet", init_planner="RUN", schedule="fixed-point")
    assert [tuned.phase(e) for e in range(tuned.total_epochs)] == [(1.0, 1.0, 1, 1)] * 9
    assert tuned.stage_lr("joint", 0.5, 8) == pytest.approx(tuned.lr)
    # best.pt: the last phase's epochs (the K it keeps), a workspace run's workspace epochs
    assert [e for e in range(22) if cfg.chooses_best(e)] == [20, 21]
    assert all(learn.TrainConfig(epochs=5, schedule="constant").chooses_best(e)
               for e in range(5))
    assert [e for e in range(30) if ws.chooses_best(e)] == list(range(22, 30))
    with pytest.raises(ValueError, match=r"unknown --schedule 'ramp'"):
        learn.TrainConfig(schedule="ramp")


def test_coarse_to_fine_is_a_fresh_implicit_planners_default_from_36_bins():
    cfg = learn.TrainConfig(bins=36)
    assert cfg.planner_schedule == "coarse-to-fine" and cfg.total_epochs == 23
    phases = [cfg.phase(e) for e in range(23)]
    # the fixed-point phases on grids pooled to 18 bins, then one epoch at 36 bins and 4 x K
    assert phases == ([(1.0, 1.0, 1, 2)] * 15 + [(0.2, 2.0, 1, 2)] * 5 + [(0.1, 2.0, 2, 2)] * 2
                      + [(0.1, 2.0, 4, 1)])
    assert [e for e in range(23) if cfg.chooses_best(e)] == [22]
    # however few the epochs, the last is at the full grid
    assert [learn.TrainConfig(bins=36, epochs=n).phase(n - 1)[3] for n in (1, 2, 4)] == [1] * 3
    assert learn.TrainConfig(bins=36, epochs=4).phase(2)[3] == 2
    # below 36 bins, from --init-planner, unrolled, or upsampled/tiled: not coarse-to-fine
    for kw in ({}, {"bins": 36, "init_planner": "RUN"}, {"bins": 36, "planner": "convgppn"},
               {"bins": 36, "upsample": 2}):
        assert learn.TrainConfig(**kw).planner_schedule != "coarse-to-fine", kw
    # the workspace task from 36 bins: no joint stage by default (joint tuning lowered every
    # measured 36-bin run: docs/studies/workspace.md)
    assert learn.TrainConfig(bins=36, mapper="unet").stage_epochs() == (23, 6, 0)
    assert learn.TrainConfig(bins=18, mapper="unet").stage_epochs() == (22, 6, 3)
    assert "its first 22 epochs on grids pooled to 18 bins" in learn.plan_text(
        cfg, learn.stage_plan(cfg, 60, 100, 10))
    with pytest.raises(ValueError, match="not an even number >= 8"):
        learn.TrainConfig(bins=37, schedule="coarse-to-fine")
    with pytest.raises(ValueError, match="cannot also tile or upsample"):
        learn.TrainConfig(bins=36, schedule="coarse-to-fine", tile=2)


def test_a_saved_config_with_a_retired_flag_reads_at_its_value_or_is_refused():
    """--diverge-residual, --diverge-share, --unconverged-warn and --joint-epochs are gone: a
    config.json holding them at today's constants (every published run) still reads; another
    value trained something today's flags cannot say."""
    saved = {"train": {"diverge_residual": 0.5, "diverge_share": 0.5, "unconverged_warn": 0.1,
                       "joint_epochs": None, "epochs": 3}}
    assert learn.runs_config_from(saved).epochs == 3
    saved["train"]["diverge_share"] = 0.3
    with pytest.raises(ValueError, match=r"--diverge-share 0.3, a flag since retired"):
        learn.runs_config_from(saved)
