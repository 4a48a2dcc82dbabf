"""MuJoCo execution of joint paths: kinematic (qpos + collision) or dynamic (position actuators).

Contacts are MuJoCo's own arm-obstacle pairs in `data.contact`, checked at every sample
(kinematic) or physics step (dynamic). Clearance is the smallest `mj_geomDistance` between an arm
and an obstacle geom at each recorded sample, capped at `MotionConfig.clearance_max`, negative
while penetrating (contact distances with a geom gap are cheaper but up to ~1 mm off).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import mujoco
import numpy as np

from arm_idp.motion.path import _TWO_PI, Plan, interpolate, min_jerk_reference, unwrap_path

_JOINTS = ("joint1", "joint2")
_ARM_GEOMS = ("link1", "link2")
_OBSTACLE_PREFIX = "obstacle"
_TIP_SITE = "tip"


@dataclass(frozen=True)
class MotionConfig:
    """How a cell path is interpolated and executed, and what counts as success."""

    substeps: int = field(default=10, metadata={"help": "interpolated samples per cell step"})
    goal_tol: float = field(default=0.05, metadata={
        "help": "rad; reached = every joint within this of the goal cell centre at the end"})
    clearance_max: float = field(default=0.25, metadata={
        "help": "m; clearance is measured up to this distance (mj_geomDistance distmax)"})
    attempt_blocked: bool = field(default=True, metadata={
        "help": "execute a policy's final move into an occupied cell, so the video shows it"})
    step_time: float = field(default=0.25, metadata={
        "help": "s of simulated time per cell step (dynamic; min-jerk profile per step)"})
    settle_time: float = field(default=0.5, metadata={
        "help": "s the goal reference is held after the path ends (dynamic)"})
    feedforward: bool = field(default=True, metadata={
        "help": "dynamic: add velocity and inverse-dynamics feedforward to the position targets"})
    kp: float | None = field(default=None, metadata={
        "help": "position gain (N m / rad) set at run time; None keeps the MJCF's"})
    kv: float | None = field(default=None, metadata={
        "help": "velocity gain (N m s / rad) set at run time; None keeps the MJCF's"})
    force_limit: float | None = field(default=3.0, metadata={
        "help": "N m; actuator force range ±this, set at run time (None keeps the MJCF's). Free "
                "expert motions need < 2; the limit keeps a blocked arm from being driven deep "
                "into a thin obstacle prism, where contact normals flip and the simulation kicks"})

    def __post_init__(self) -> None:
        # Every number must be finite and positive (a negative kp drives the arm away from its
        # target: it diverged by 7 rad); settle_time alone may be 0 (no hold after the path).
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or value is None:
                continue
            may_be_zero = f.name == "settle_time"
            if not (math.isfinite(value) and (value >= 0 if may_be_zero else value > 0)):
                bound = ">= 0" if may_be_zero else "> 0"
                raise ValueError(f"{f.name} must be a finite number {bound}, got {value}")
        if self.substeps != int(self.substeps):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps}")


@dataclass
class Execution:
    """One executed motion. Arrays are per recorded sample (T of them)."""

    mode: str                  # "kinematic" | "dynamic"
    q: np.ndarray              # (T, 2) float64 rad, executed joint angles (unwrapped)
    q_ref: np.ndarray          # (T, 2) float64 rad, reference (equals q when kinematic)
    tip: np.ndarray            # (T, 3) float64 m, end-effector site position
    contacts: np.ndarray       # (T,) int, arm-obstacle pairs with distance < 0 at each sample
    clearance: np.ndarray      # (T,) float64 m, smallest arm-obstacle distance (<= clearance_max)
    contact_steps: int         # samples (kinematic) or physics steps (dynamic) with a contact
    goal_q: np.ndarray         # (2,) float64 rad, goal cell centre in the unwrapped frame
    goal_tol: float
    gains: dict[str, float | None]
    sim_warnings: int = 0      # MuJoCo warnings raised (dynamic; e.g. unstable accelerations)

    @property
    def final_error(self) -> float:
        """Largest joint error (rad) between the last sample and the goal centre."""
        return float(np.max(np.abs(self.q[-1] - self.goal_q)))

    @property
    def reached(self) -> bool:
        return self.final_error <= self.goal_tol

    @property
    def success(self) -> bool:
        return self.reached and self.contact_steps == 0

    @property
    def tracking_error(self) -> np.ndarray:
        """(T,) float64 rad, largest joint deviation from the reference."""
        return np.max(np.abs(self.q - self.q_ref), axis=1)

    def summary(self) -> dict[str, Any]:
        """JSON-ready numbers: reached, contacts, clearance, tracking and final error."""
        penetration = -min(0.0, float(self.clearance.min()))
        track = self.tracking_error
        first = np.flatnonzero(self.contacts > 0)
        return {
            "mode": self.mode, "reached": self.reached, "success": self.success,
            "contacts": int(self.contact_steps), "contact_samples": int((self.contacts > 0).sum()),
            "first_contact_sample": int(first[0]) if first.size else None,
            "max_penetration": penetration, "min_clearance": float(self.clearance.min()),
            "final_error": self.final_error, "tracking_error_max": float(track.max()),
            "tracking_error_rms": float(np.sqrt(np.mean(track ** 2))), "samples": len(self.q),
            "gains": self.gains, "sim_warnings": self.sim_warnings,
        }


def load_model(mjcf: str, config: MotionConfig = MotionConfig()) -> mujoco.MjModel:
    """Compiles a scene MJCF for execution: no actuator control limits (references are unwrapped
    angles beyond [0, 2π)), config.kp / kv / force_limit applied when given (this copy only)."""
    model = mujoco.MjModel.from_xml_string(mjcf)
    for name in _JOINTS:
        act = model.actuator(name).id
        model.actuator_ctrllimited[act] = 0
        if config.kp is not None:  # position actuator: force = kp·(ctrl − q) − kv·q̇
            model.actuator_gainprm[act, 0] = config.kp
            model.actuator_biasprm[act, 1] = -config.kp
        if config.kv is not None:
            model.actuator_biasprm[act, 2] = -config.kv
        if config.force_limit is not None:
            model.actuator_forcelimited[act] = 1
            model.actuator_forcerange[act] = (-config.force_limit, config.force_limit)
    return model


def actuator_gains(model: mujoco.MjModel) -> dict[str, float]:
    """Returns kp, kv, force limit (None = unlimited) of actuator joint1 and joint1's damping."""
    act = model.actuator(_JOINTS[0]).id
    limited = bool(model.actuator_forcelimited[act])
    return {"kp": float(model.actuator_gainprm[act, 0]),
            "kv": float(-model.actuator_biasprm[act, 2]),
            "force_limit": float(model.actuator_forcerange[act, 1]) if limited else None,
            "joint_damping": float(model.dof_damping[model.joint(_JOINTS[0]).dofadr[0]])}


class _Probe:
    """Arm-obstacle contacts (from data.contact, vectorised) and clearance (mj_geomDistance)."""

    def __init__(self, model: mujoco.MjModel, clearance_max: float):
        self.model, self.clearance_max = model, clearance_max
        self.arm = [model.geom(name).id for name in _ARM_GEOMS]
        self.obstacles = obstacle_geoms(model)
        self.is_arm = np.isin(np.arange(model.ngeom), self.arm)
        self.is_obstacle = np.isin(np.arange(model.ngeom), self.obstacles)

    def contacts(self, data: mujoco.MjData) -> int:
        """Arm-obstacle contact pairs with distance < 0 in data.contact (after collision)."""
        if data.ncon == 0:
            return 0
        geom = data.contact.geom  # (ncon, 2)
        pair = (self.is_arm[geom[:, 0]] & self.is_obstacle[geom[:, 1]]) | (
            self.is_arm[geom[:, 1]] & self.is_obstacle[geom[:, 0]])
        return int((data.contact.dist[pair] < 0).sum())

    def clearance(self, data: mujoco.MjData) -> float:
        """Smallest arm-obstacle signed distance (m), capped at clearance_max (after kinematics)."""
        return min([self.clearance_max] + [
            mujoco.mj_geomDistance(self.model, data, a, b, self.clearance_max, None)
            for a in self.arm for b in self.obstacles])


def obstacle_geoms(model: mujoco.MjModel) -> list[int]:
    """Ids of the obstacle geoms (obstacle{i}_part{j}) of a scene model."""
    return [g for g in range(model.ngeom) if model.geom(g).name.startswith(_OBSTACLE_PREFIX)]


def _addresses(model: mujoco.MjModel) -> tuple[list[int], list[int], list[int]]:
    qpos = [int(model.joint(n).qposadr[0]) for n in _JOINTS]
    dof = [int(model.joint(n).dofadr[0]) for n in _JOINTS]
    act = [model.actuator(n).id for n in _JOINTS]
    return qpos, dof, act


def execute_kinematic(model: mujoco.MjModel, q_path: np.ndarray, goal_q: np.ndarray,
                      config: MotionConfig = MotionConfig()) -> Execution:
    """Sets qpos to every sample of the dense path q_path (T, 2) rad and runs kinematics and
    collision (mj_fwdPosition); goal_q (2,) is the goal centre in q_path's unwrapped frame."""
    data = mujoco.MjData(model)
    qpos, _, _ = _addresses(model)
    probe, site = _Probe(model, config.clearance_max), model.site(_TIP_SITE).id
    n = len(q_path)
    contacts, clearance, tip = np.zeros(n, int), np.zeros(n), np.zeros((n, 3))
    for k, q in enumerate(q_path):
        data.qpos[qpos] = q
        mujoco.mj_fwdPosition(model, data)
        contacts[k], clearance[k] = probe.contacts(data), probe.clearance(data)
        tip[k] = data.site_xpos[site]
    return Execution("kinematic", np.array(q_path, float), np.array(q_path, float), tip, contacts,
                     clearance, int((contacts > 0).sum()), np.asarray(goal_q, float),
                     config.goal_tol, actuator_gains(model))


def execute_dynamic(model: mujoco.MjModel, waypoints: np.ndarray, goal_q: np.ndarray,
                    config: MotionConfig = MotionConfig()) -> Execution:
    """Drives the position actuators along a min-jerk reference with mj_step, then holds the goal.

    Each cell step lasts step_time (whole physics steps); reference and contacts are evaluated at
    every physics step, the state recorded `substeps` times per cell step (so the recorded
    reference is `interpolate(waypoints, substeps, "min-jerk")`). With config.feedforward
    ctrl = q_ref + (kv·q̇_ref + τ_ff)/kp, τ_ff from mj_inverse at (q_ref, q̇_ref, q̈_ref): the servo
    force kp(ctrl − q) − kv·q̇ then equals τ_ff + kp(q_ref − q) + kv(q̇_ref − q̇), a PD tracker with
    computed-torque feedforward built from the position actuators alone. waypoints (T, 2) rad
    (`unwrap_path`), goal_q as in `execute_kinematic`; (T-1)·substeps + 1 + settle samples.
    """
    data = mujoco.MjData(model)
    qpos, dof, act = _addresses(model)
    probe, site = _Probe(model, config.clearance_max), model.site(_TIP_SITE).id
    dt = model.opt.timestep
    inner = max(1, round(config.step_time / config.substeps / dt))  # physics steps per sample
    step_time = inner * config.substeps * dt
    settle = int(np.ceil(config.settle_time / (inner * dt)))
    waypoints = np.asarray(waypoints, dtype=np.float64)
    q_ref, dq_ref, ddq_ref = min_jerk_reference(waypoints, inner * config.substeps)
    hold = settle * inner  # physics steps at the goal after the path
    q_ref = np.concatenate([q_ref, np.repeat(q_ref[-1:], hold, axis=0)])
    dq_ref = np.concatenate([dq_ref / step_time, np.zeros((hold, 2))])
    ddq_ref = np.concatenate([ddq_ref / step_time ** 2, np.zeros((hold, 2))])
    ctrl = q_ref.copy()
    if config.feedforward:
        gains = actuator_gains(model)
        tau_ff = _inverse_dynamics(model, q_ref, dq_ref, ddq_ref)  # (T, 2) N m
        ctrl += (gains["kv"] * dq_ref + tau_ff) / gains["kp"]
    data.qpos[qpos], data.ctrl[act] = q_ref[0], ctrl[0]
    data.qvel[dof] = 0.0
    mujoco.mj_forward(model, data)
    n = (len(q_ref) - 1) // inner + 1  # recorded samples: every `inner`-th physics step
    q, contacts, tip = np.zeros((n, 2)), np.zeros(n, int), np.zeros((n, 3))
    clearance = np.full(n, config.clearance_max)
    q[0], tip[0] = data.qpos[qpos], data.site_xpos[site]
    contacts[0], clearance[0] = probe.contacts(data), probe.clearance(data)
    contact_steps = int(contacts[0] > 0)
    for k in range(1, len(q_ref)):
        data.ctrl[act] = ctrl[k]
        mujoco.mj_step(model, data)  # data.contact now describes the state this step started at
        c = probe.contacts(data)
        contact_steps += c > 0
        r = (k + inner - 1) // inner  # the sample this physics step ends in
        contacts[r] = max(contacts[r], c)
        if k % inner == 0:
            mujoco.mj_kinematics(model, data)  # geom poses of the new state, for the distances
            q[r], tip[r], clearance[r] = data.qpos[qpos], data.site_xpos[site], probe.clearance(data)
    warnings = int(sum(w.number for w in data.warning))
    return Execution("dynamic", q, q_ref[::inner], tip, contacts, clearance, int(contact_steps),
                     np.asarray(goal_q, float), config.goal_tol, actuator_gains(model), warnings)


def _inverse_dynamics(model: mujoco.MjModel, q: np.ndarray, dq: np.ndarray,
                      ddq: np.ndarray) -> np.ndarray:
    """(T, 2) joint torques (N m) realising (q, q̇, q̈), joint damping included (mj_inverse)."""
    data = mujoco.MjData(model)
    qpos, dof, _ = _addresses(model)
    tau = np.zeros_like(q)
    for k in range(len(q)):
        data.qpos[qpos], data.qvel[dof], data.qacc[dof] = q[k], dq[k], ddq[k]
        mujoco.mj_inverse(model, data)
        tau[k] = data.qfrc_inverse[dof]
    return tau


def execute_plan(mjcf: str, plan: Plan, bins: int, dynamic: bool = False,
                 config: MotionConfig = MotionConfig(),
                 model: mujoco.MjModel | None = None) -> tuple[Execution, np.ndarray]:
    """Unwraps, interpolates and executes a plan on a scene: (execution, waypoints (T, 2) rad)."""
    model = load_model(mjcf, config) if model is None else model
    cells = plan.executed_cells(config.attempt_blocked)
    waypoints = unwrap_path(cells, bins)
    goal_q = _goal_in_frame(waypoints[-1], plan.goal, bins)
    if dynamic:
        return execute_dynamic(model, waypoints, goal_q, config), waypoints
    dense = interpolate(waypoints, config.substeps)
    return execute_kinematic(model, dense, goal_q, config), waypoints


def _goal_in_frame(q_end: np.ndarray, goal: tuple[int, int], bins: int) -> np.ndarray:
    """The goal centre shifted by whole turns to lie nearest q_end (its unwrapped frame)."""
    centre = (np.asarray(goal, float) + 0.5) * _TWO_PI / bins
    return centre + _TWO_PI * np.round((q_end - centre) / _TWO_PI)
