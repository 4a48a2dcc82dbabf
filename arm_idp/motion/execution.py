"""Execute C-space plans in MuJoCo: cell path -> joint motion -> contacts, clearance, video.

A plan is a path of C-space cells (SPEC §3-§4). It becomes joint waypoints at cell centres, unwrapped
so every step moves one joint by ±Δ (the 0/2π seam is crossed the short way), then a dense
interpolation that is executed on the scene's stored MJCF, either kinematically (set `qpos`, run
kinematics and collision) or dynamically (drive the position actuators with `mj_step`).

Contacts are MuJoCo's own: the arm-obstacle pairs in `data.contact` (what the simulator pushes
against), checked at every sample (kinematic) or every physics step (dynamic). Clearance is the
smallest `mj_geomDistance` between an arm geom (link1, link2) and an obstacle geom
(obstacle{i}_part{j}) at each recorded sample, capped at `MotionConfig.clearance_max`; negative
while penetrating. (Contact distances with a geom gap would be cheaper but are up to ~1 mm off in
the margin region; `tests/test_motion.py` checks the clearance against the exact planar distance.)
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import mujoco
import numpy as np

from arm_idp import expert

_JOINTS = ("joint1", "joint2")
_ARM_GEOMS = ("link1", "link2")
_OBSTACLE_PREFIX = "obstacle"
_TIP_SITE = "tip"
_CAMERA = "top"
_VIDEO_SUFFIXES = (".mp4", ".gif")
_X264_PRESET = "veryfast"  # ~2x the encode speed of the default "medium" for flat synthetic frames
_MS_PER_S = 1000.0
_TWO_PI = 2.0 * np.pi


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
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if self.goal_tol <= 0 or self.clearance_max <= 0:
            raise ValueError("goal_tol and clearance_max must be > 0")
        if self.step_time <= 0 or self.settle_time < 0:
            raise ValueError("step_time must be > 0 and settle_time >= 0")


@dataclass(frozen=True)
class RenderConfig:
    """How an execution becomes video frames."""

    size: int = field(default=480, metadata={"help": "MuJoCo frame height = width (px); even"})
    fps: int = field(default=30, metadata={"help": "video frames per second"})
    shadows: bool = field(default=False, metadata={"help": "shadows and reflections (4-5x slower)"})
    hold_frames: int = field(default=15, metadata={"help": "copies of the last frame at the end"})
    trace_height: float = field(default=0.06, metadata={
        "help": "m; z of the end-effector trace, above the obstacle prisms"})
    trace_width: float = field(default=0.005, metadata={"help": "m; trace line width"})

    def __post_init__(self) -> None:
        if self.size < 16 or self.size % 2:
            raise ValueError(f"size must be an even integer >= 16, got {self.size}")
        if self.fps < 1 or self.hold_frames < 0:
            raise ValueError("fps must be >= 1 and hold_frames >= 0")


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


# ----------------------------------------------------------------------------- path -> motion

def unwrap_path(path: np.ndarray, bins: int) -> np.ndarray:
    """Joint waypoints at cell centres, each step ±Δ on one joint (the seam crossed the short way).

    Args:
        path: (T, 2) int cell indices (i, j); consecutive cells are torus neighbours or equal.
        bins: n, cells per joint; Δ = 2π/n.
    Returns:
        (T, 2) float64 rad; row 0 is the start cell centre ((i+½)Δ, (j+½)Δ) in [0, 2π), later rows
        may leave [0, 2π) so that the motion is continuous.
    Raises:
        ValueError: a step that is not a single ±1 move of one joint (mod n).
    """
    path = np.asarray(path, dtype=np.int64).reshape(-1, 2)
    delta = _TWO_PI / bins
    steps = (np.diff(path, axis=0) + bins // 2) % bins - bins // 2  # (T-1, 2) in [-n/2, n/2)
    bad = np.flatnonzero(np.abs(steps).sum(axis=1) > 1)
    if bad.size:
        raise ValueError(f"path step {bad[0]} {path[bad[0]].tolist()} -> {path[bad[0] + 1].tolist()}"
                         f" is not a move to a neighbouring cell on the {bins}-bin torus")
    start = (path[0] % bins + 0.5) * delta
    return start + delta * np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])


def interpolate(waypoints: np.ndarray, substeps: int, profile: str = "linear") -> np.ndarray:
    """Dense joint samples between waypoints.

    Args:
        waypoints: (T, 2) float64 rad.
        substeps: samples per segment; the result has (T-1)·substeps + 1 rows and hits every
            waypoint.
        profile: "linear" (even spacing) or "min-jerk" (10s³−15s⁴+6s⁵: zero velocity and
            acceleration at every waypoint, used as the dynamic reference).
    Returns:
        ((T-1)·substeps + 1, 2) float64 rad.
    """
    shapes = {"linear": lambda s: s, "min-jerk": lambda s: s ** 3 * (10 - 15 * s + 6 * s ** 2)}
    if profile not in shapes:
        raise ValueError(f"unknown profile {profile!r}; choose from {sorted(shapes)}")
    waypoints = np.asarray(waypoints, dtype=np.float64)
    s = shapes[profile](np.arange(substeps) / substeps)[None, :, None]  # (1, S, 1)
    segments = waypoints[:-1, None] + s * np.diff(waypoints, axis=0)[:, None]  # (T-1, S, 2)
    return np.concatenate([segments.reshape(-1, 2), waypoints[-1:]])


def expert_actions(opt_actions: np.ndarray) -> np.ndarray:
    """Greedy expert policy: the lowest optimal action bit of every cell (0 where none).

    Args:
        opt_actions: (..., n, n) uint8 bitmask of optimal actions (SPEC §4).
    Returns:
        (..., n, n) int64 action indices in 0..3.
    """
    shifts = np.arange(len(expert.ACTIONS))
    bits = (np.asarray(opt_actions, dtype=np.int64)[..., None] >> shifts) & 1  # (..., n, n, 4)
    return np.where(bits.any(-1), bits.argmax(-1), 0)


@dataclass
class Plan:
    """A rolled-out policy: the visited cells and what happened."""

    cells: np.ndarray               # (T, 2) int64 visited cells, start first
    status: str                     # metrics.rollout's status string
    reached_goal: bool              # the last visited cell is the goal
    blocked_cell: tuple[int, int] | None   # occupied cell the final action tried to enter
    goal: tuple[int, int]

    def executed_cells(self, attempt_blocked: bool) -> np.ndarray:
        """(T or T+1, 2) cells to execute: the path, plus the blocked move when asked for."""
        if attempt_blocked and self.blocked_cell is not None:
            return np.concatenate([self.cells, np.asarray([self.blocked_cell])])
        return self.cells


def plan_path(actions: np.ndarray, occupancy: np.ndarray, start: np.ndarray,
              goal: np.ndarray) -> Plan:
    """Greedy rollout of a policy (metrics.rollout) from start, with the blocked move, if any.

    Args:
        actions: (n, n) int action per cell, 0..3 = N, W, S, E (SPEC §4).
        occupancy: (n, n) uint8, 1 = occupied, axis 0 = θ1.
        start, goal: (2,) int cell indices.
    """
    from arm_idp import metrics  # local: metrics pulls in torch, which kinematics alone never needs

    actions = np.asarray(actions, dtype=np.int64)
    occupancy = np.asarray(occupancy, dtype=np.uint8)
    start, goal = np.asarray(start, dtype=np.int64), np.asarray(goal, dtype=np.int64)
    cells, status = metrics.rollout(actions, occupancy, start, goal)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    last = cells[-1]
    reached = bool(np.array_equal(last, goal))
    blocked = None
    if not reached:
        target = (last + expert.ACTION_DELTAS[actions[tuple(last)]]) % occupancy.shape[0]
        if occupancy[tuple(target)]:
            blocked = (int(target[0]), int(target[1]))
    return Plan(cells, str(status), reached, blocked, (int(goal[0]), int(goal[1])))


# ----------------------------------------------------------------------------- MuJoCo execution

def load_model(mjcf: str, config: MotionConfig = MotionConfig()) -> mujoco.MjModel:
    """Compiles a scene MJCF and prepares it for execution (run-time changes, in this copy only).

    Drops actuator control limits (references are unwrapped angles beyond [0, 2π)) and applies
    config.kp / config.kv / config.force_limit to the position actuators when given.
    """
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
        self.obstacles = [g for g in range(model.ngeom)
                          if model.geom(g).name.startswith(_OBSTACLE_PREFIX)]
        self.is_arm = np.zeros(model.ngeom, dtype=bool)
        self.is_obstacle = np.zeros(model.ngeom, dtype=bool)
        self.is_arm[self.arm] = True
        self.is_obstacle[self.obstacles] = True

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


def _addresses(model: mujoco.MjModel) -> tuple[list[int], list[int], list[int]]:
    qpos = [int(model.joint(n).qposadr[0]) for n in _JOINTS]
    dof = [int(model.joint(n).dofadr[0]) for n in _JOINTS]
    act = [model.actuator(n).id for n in _JOINTS]
    return qpos, dof, act


def execute_kinematic(model: mujoco.MjModel, q_path: np.ndarray, goal_q: np.ndarray,
                      config: MotionConfig = MotionConfig()) -> Execution:
    """Sets qpos to every sample of q_path and runs kinematics + collision (mj_fwdPosition).

    Args:
        model: from `load_model`.
        q_path: (T, 2) float64 rad dense joint path.
        goal_q: (2,) float64 rad goal centre in q_path's unwrapped frame.
    """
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


def min_jerk_reference(waypoints: np.ndarray, samples: int) -> tuple[np.ndarray, ...]:
    """Min-jerk reference between waypoints, each segment lasting one unit of time.

    Args:
        waypoints: (T, 2) float64 rad.
        samples: samples per segment.
    Returns:
        (q, dq, ddq), each ((T-1)·samples + 1, 2) float64: rad, rad per segment time, rad per
        segment time²; divide by step_time and step_time² for SI units.
    """
    u = np.arange(samples) / samples  # (S,)
    diff = np.diff(waypoints, axis=0)[:, None]  # (T-1, 1, 2)
    shape = [u ** 3 * (10 - 15 * u + 6 * u ** 2), 30 * u ** 2 * (1 - u) ** 2,
             60 * u * (1 - u) * (1 - 2 * u)]
    q = waypoints[:-1, None] + shape[0][None, :, None] * diff  # (T-1, S, 2)
    out = [np.concatenate([q.reshape(-1, 2), waypoints[-1:]])]
    for s in shape[1:]:
        out.append(np.concatenate([(s[None, :, None] * diff).reshape(-1, 2), np.zeros((1, 2))]))
    return tuple(out)


def execute_dynamic(model: mujoco.MjModel, waypoints: np.ndarray, goal_q: np.ndarray,
                    config: MotionConfig = MotionConfig()) -> Execution:
    """Drives the position actuators along a min-jerk reference with mj_step, then holds the goal.

    Each cell step lasts step_time (a whole number of physics steps); the reference is evaluated at
    every physics step, contacts are checked after every physics step and the state is recorded
    `substeps` times per cell step, so the recorded reference equals
    `interpolate(waypoints, substeps, "min-jerk")`. With config.feedforward the control is
    ctrl = q_ref + (kv·q̇_ref + τ_ff)/kp, τ_ff from mj_inverse at (q_ref, q̇_ref, q̈_ref): the servo
    force kp(ctrl − q) − kv·q̇ then equals τ_ff + kp(q_ref − q) + kv(q̇_ref − q̇), a PD tracker with
    computed-torque feedforward built from the position actuators alone.

    Args:
        model: from `load_model`.
        waypoints: (T, 2) float64 rad, e.g. `unwrap_path(cells, bins)`.
        goal_q: (2,) float64 rad goal centre in the waypoints' unwrapped frame.
    Returns:
        An Execution with (T-1)·substeps + 1 + settle samples.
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
    """Unwraps, interpolates and executes a plan on a scene.

    Returns:
        (execution, waypoints (T, 2) float64 rad of the executed cells).
    """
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


def report(plan: Plan, execution: Execution, bins: int, optimal_length: int | None = None,
           **extra: Any) -> dict[str, Any]:
    """JSON-ready report of a plan and its execution. Success needs both the plan and the motion."""
    out = {"status": plan.status, "plan_reached_goal": plan.reached_goal, "bins": bins,
           "start": plan.cells[0].tolist(), "goal": list(plan.goal),
           "path_length": len(plan.cells) - 1, "optimal_length": optimal_length,
           "blocked_cell": list(plan.blocked_cell) if plan.blocked_cell else None,
           "path": plan.cells.tolist()}
    out.update(execution.summary())
    out["reached"] = bool(out["reached"] and plan.reached_goal)
    out["success"] = bool(out["success"] and plan.reached_goal)
    out.update(extra)
    return out


def replay_sample(mjcf: str, sample: dict[str, Any], actions: np.ndarray, bins: int,
                  dynamic: bool = False, config: MotionConfig = MotionConfig(),
                  ) -> tuple[Plan, Execution, dict[str, Any], mujoco.MjModel]:
    """Plans with a policy on one dataset sample and executes the plan on its scene.

    Args:
        mjcf: the scene's stored MJCF.
        sample: an `ArmDataset` item (tensors or arrays): occupancy (1, n, n), start (2,), goal (2,),
            dist (n, n).
        actions: (n, n) int policy (0..3 per cell).
    Returns:
        (plan, execution, report dict, the prepared model).
    """
    occupancy = _numpy(sample["occupancy"]).reshape(bins, bins).round().astype(np.uint8)
    start, goal = _numpy(sample["start"]).astype(int), _numpy(sample["goal"]).astype(int)
    plan = plan_path(_numpy(actions).reshape(bins, bins), occupancy, start, goal)
    model = load_model(mjcf, config)
    execution, _ = execute_plan(mjcf, plan, bins, dynamic, config, model)
    optimal = int(_numpy(sample["dist"])[tuple(start)])
    return plan, execution, report(plan, execution, bins, optimal), model


def _numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


ActionsFn = Callable[[dict[str, Any]], Any]
_MAX_LISTED = 20  # failures listed by index in evaluate_executed's result


def evaluate_executed(data_path: str | Path, split: str, bins: int, count: int | None = None,
                      actions_fn: ActionsFn | None = None, run: Any = None, dynamic: bool = False,
                      config: MotionConfig = MotionConfig(), *, first: int = 0, batch_size: int = 32,
                      device: str = "cpu", progress: bool = False) -> dict[str, Any]:
    """Executed success (SPEC §4) of a policy on the first `count` scenes of a split.

    The policy is actions_fn, else the trained run (a run directory or a `runs.load_run` result,
    planning through `runs.predict_actions`, i.e. through the mapper when the run has one), else the
    BFS expert (lowest optimal action bit of opt_actions).

    Args:
        data_path, split, bins: the HDF5 dataset (SPEC §6), its split and grid size.
        count: scenes to evaluate (None = all from `first` on).
        actions_fn: batch (dict of stacked `ArmDataset` tensors, B first) -> (B, n, n) int actions.
        dynamic: execute with mj_step and the position actuators instead of kinematically.
    Returns:
        dict: n, executed_success, plan_success (reached the goal cell in C-space), reached,
        collided (share with any arm-obstacle contact), mean_path_ratio (path / optimal length over
        plans that reached), tracking_error_max / _mean (rad), min_clearance (m, over executions
        without contact), unstable (share with MuJoCo warnings), mode, policy, and up to 20
        failures as {index, status, contacts}.
    """
    import torch  # local: only dataset evaluation needs torch

    from arm_idp import dataset

    data = dataset.ArmDataset(data_path, split, bins)
    stop = len(data) if count is None else min(len(data), first + count)
    policy = "custom"
    if actions_fn is None and run is not None:
        from arm_idp import runs  # local: trained runs pull in the planners

        run = runs.load_run(run, device) if isinstance(run, (str, Path)) else run
        actions_fn, policy = (lambda batch: runs.predict_actions(run, batch)), "run"
    elif actions_fn is None:
        actions_fn, policy = (lambda batch: expert_actions(_numpy(batch["opt_actions"]))), "expert"
    reports = []
    # One validated handle for the stored MJCF strings (SPEC §6 `mjcf`): dataset.read_scene opens
    # and checks the file per call (~25 ms), longer than a kinematic execution.
    with dataset.open_checked(data_path) as f:
        stored = f[split]["mjcf"].asstr()
        for lo in _progress(range(first, stop, batch_size), progress):
            hi = min(stop, lo + batch_size)
            samples = [data[i] for i in range(lo, hi)]
            mjcfs = stored[lo:hi]
            batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
            with torch.no_grad():
                actions = _numpy(actions_fn(batch))
            for b, sample in enumerate(samples):
                _, _, rep, _ = replay_sample(mjcfs[b], sample, actions[b], bins, dynamic, config)
                reports.append(dict(rep, index=int(sample["index"])))
    return summarize(reports, mode="dynamic" if dynamic else "kinematic", policy=policy)


def _progress(iterable: Iterable, enabled: bool) -> Iterable:
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, unit="batch")


def summarize(reports: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    """Aggregates per-scene reports (from `report`) into rates and extremes."""
    n = len(reports)
    if n == 0:
        return dict(n=0, **extra)
    share = lambda key: float(np.mean([bool(r[key]) for r in reports]))  # noqa: E731
    ratios = [r["path_length"] / r["optimal_length"] for r in reports
              if r["plan_reached_goal"] and r["optimal_length"]]
    clear = [r["min_clearance"] for r in reports if r["contacts"] == 0]
    track = [r["tracking_error_max"] for r in reports]
    failures = [{"index": r.get("index"), "status": r["status"], "contacts": r["contacts"]}
                for r in reports if not r["success"]]
    return dict(n=n, executed_success=share("success"), plan_success=share("plan_reached_goal"),
                reached=share("reached"),
                collided=float(np.mean([r["contacts"] > 0 for r in reports])),
                mean_path_ratio=float(np.mean(ratios)) if ratios else None,
                tracking_error_max=float(np.max(track)), tracking_error_mean=float(np.mean(track)),
                unstable=float(np.mean([r.get("sim_warnings", 0) > 0 for r in reports])),
                min_clearance=float(np.min(clear)) if clear else None, n_failures=len(failures),
                failures=failures[:_MAX_LISTED], **extra)


# ----------------------------------------------------------------------------- rendering

class GLUnavailableError(RuntimeError):
    """No OpenGL context could be made for MuJoCo's renderer."""


GL_HINT = ("no headless OpenGL context for MuJoCo (MUJOCO_GL={backend!r}): install libegl1 and "
           "libgl1-mesa-dri for MUJOCO_GL=egl, or libosmesa6 for MUJOCO_GL=osmesa")

# Panel colours (RGB uint8): free, occupied, path, start, goal, current cell, blocked, grid, dot.
_FREE, _OCCUPIED, _PATH = (236, 236, 236), (70, 70, 78), (120, 170, 235)
_START, _GOAL, _CURRENT, _BLOCKED = (60, 170, 80), (215, 60, 60), (250, 200, 40), (245, 130, 20)
_GRID, _DOT = (200, 200, 200), (20, 20, 20)
_ARM_RGBA, _CONTACT_RGBA = (0.95, 0.6, 0.15, 1.0), (0.9, 0.1, 0.1, 1.0)
_GHOST_RGBA, _TRACE_RGBA = (0.2, 0.8, 0.3, 0.45), (0.2, 0.55, 1.0, 1.0)
_FLOOR_RGBA, _FLOOR_HALF = (0.94, 0.94, 0.91, 1.0), (1.0, 1.0, 0.001)  # visual backdrop, z = -depth
_HEADLIGHT = {"ambient": 0.45, "diffuse": 0.6}  # brighter than MuJoCo's 0.1 / 0.4 for flat top views
_HEADLIGHT_WITH_SHADOWS = {"ambient": 0.35, "diffuse": 0.25}  # dimmer: leaves room for shadows
# With shadows on, a spot light from the upper left casts them onto the backdrop (the stored
# models have no light of their own and the headlight casts none).
_SHADOW_LIGHT = {"pos": (-1.2, 1.2, 2.0), "dir": (0.45, -0.45, -0.77), "diffuse": 0.6,
                 "cutoff": 45.0, "exponent": 10.0, "range": 10.0, "attenuation": (1.0, 0.0, 0.0),
                 "bulbradius": 0.02, "softness": 0.2}  # MuJoCo's <light> defaults, spot type
_VIEW_METRES = 2.0  # camera `top` shows [-1, 1]² (SPEC §5): metres across the view
_MAX_TRACE = 200      # segments drawn; longer traces are subsampled to keep frames fast
_DOT_FRACTION = 60    # dot radius = size / this
_TEXT_XY, _TEXT_RGB = (6, 4), (20, 20, 20)


def draw_cspace(occupancy: np.ndarray, cells: np.ndarray, size: int, *, goal: tuple[int, int],
                blocked: tuple[int, int] | None = None, current: np.ndarray | None = None,
                q: np.ndarray | None = None) -> np.ndarray:
    """C-space panel: occupancy, the path's cells, start, goal, current cell and configuration.

    Args:
        occupancy: (n, n) uint8, 1 = occupied; rows (axis 0) are θ1 from 0 at the top, columns θ2.
        cells: (T, 2) int path cells (start first).
        size: panel height = width (px).
        goal, blocked, current: cells to mark; q: (2,) rad configuration drawn as a dot (mod 2π).
    Returns:
        (size, size, 3) uint8 RGB.
    """
    n = occupancy.shape[0]
    grid = np.where(np.asarray(occupancy, bool)[..., None], _OCCUPIED, _FREE).astype(np.uint8)
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    grid[cells[:, 0], cells[:, 1]] = _PATH
    marks = [(tuple(cells[0]), _START), (goal, _GOAL)]
    marks += [(blocked, _BLOCKED)] if blocked is not None else []
    for cell, colour in marks:
        grid[cell[0] % n, cell[1] % n] = colour
    index = np.arange(size) * n // size  # (size,) cell of each pixel row / column
    panel = grid[index[:, None], index[None, :]]  # (size, size, 3)
    edge = np.diff(index, prepend=-1) > 0  # first pixel of each cell
    panel[edge, :] = _GRID
    panel[:, edge] = _GRID
    if current is not None:
        _paint_cell(panel, current, n)
    if q is not None:
        _paint_dot(panel, q)
    return panel


def _paint_cell(panel: np.ndarray, cell: np.ndarray, n: int, colour=_CURRENT) -> None:
    """Fills one cell of a panel in place, leaving its grid lines."""
    index = np.arange(panel.shape[0]) * n // panel.shape[0]
    inner = np.diff(index, prepend=-1) == 0
    rows = np.flatnonzero((index == cell[0] % n) & inner)
    cols = np.flatnonzero((index == cell[1] % n) & inner)
    panel[rows[:, None], cols[None, :]] = colour


def _paint_dot(panel: np.ndarray, q: np.ndarray) -> None:
    """Draws configuration q (mod 2π; row = θ1, column = θ2) as a dot, in place."""
    size = panel.shape[0]
    r, c = np.mod(q, _TWO_PI) / _TWO_PI * size
    radius = max(1.0, size / _DOT_FRACTION)
    rows = np.arange(max(0, int(r - radius)), min(size, int(r + radius) + 2))
    cols = np.arange(max(0, int(c - radius)), min(size, int(c + radius) + 2))
    disc = (rows[:, None] - r) ** 2 + (cols[None, :] - c) ** 2 <= radius ** 2
    block = panel[rows[:, None], cols[None, :]]
    panel[rows[:, None], cols[None, :]] = np.where(disc[..., None], _DOT, block)


def _add_geom(scene: mujoco.MjvScene, kind: int, rgba: tuple[float, ...], size=np.zeros(3),
              pos=np.zeros(3)) -> mujoco.MjvGeom | None:
    """Appends a visual-only geom to the scene (nothing physical); None when the scene is full."""
    if scene.ngeom >= scene.maxgeom:
        return None
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, kind, np.asarray(size, float), np.asarray(pos, float),
                        np.eye(3).ravel(), np.asarray(rgba, np.float32))
    scene.ngeom += 1
    return geom


def _add_segment(scene: mujoco.MjvScene, a: np.ndarray, b: np.ndarray, width: float,
                 rgba: tuple[float, ...], kind: int = mujoco.mjtGeom.mjGEOM_CAPSULE) -> None:
    """A connector from a to b: a capsule of radius `width` m, or a line of `width` px."""
    geom = _add_geom(scene, kind, rgba)
    if geom is not None:
        mujoco.mjv_connector(geom, kind, width, np.asarray(a, float), np.asarray(b, float))


class FrameRenderer:
    """Renders an execution from camera `top` beside its C-space panel; one Renderer reused.

    Frames are (size, 2·size, 3) uint8: the MuJoCo view (arm orange, red while in contact, goal pose
    as a green ghost under the arm, end-effector trace in blue above the obstacles, on a light visual
    backdrop) on the left, the C-space panel (`draw_cspace`) on the right. The model's headlight and
    arm colours are changed at run time (this copy of the model only).
    """

    def __init__(self, model: mujoco.MjModel, config: RenderConfig = RenderConfig()):
        self.model, self.config = model, config
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, config.size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, config.size)
        try:
            self.renderer = mujoco.Renderer(model, config.size, config.size)
        except Exception as err:  # EGL/OSMesa failures surface as several exception types
            backend = os.environ.get("MUJOCO_GL", "")
            raise GLUnavailableError(GL_HINT.format(backend=backend) + f" ({err})") from err
        self.data = mujoco.MjData(model)
        self.arm = [model.geom(name).id for name in _ARM_GEOMS]
        self.qpos, _, _ = _addresses(model)
        headlight = _HEADLIGHT_WITH_SHADOWS if config.shadows else _HEADLIGHT
        model.vis.headlight.ambient[:] = headlight["ambient"]
        model.vis.headlight.diffuse[:] = headlight["diffuse"]

    def close(self) -> None:
        self.renderer.close()

    def _pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base, elbow, tip) world positions (3,) of configuration q."""
        self.data.qpos[self.qpos] = q
        mujoco.mj_kinematics(self.model, self.data)
        link2 = self.model.body(_ARM_GEOMS[1]).id
        tip = self.data.site_xpos[self.model.site(_TIP_SITE).id]
        return (self.data.xpos[self.model.body(_ARM_GEOMS[0]).id].copy(),
                self.data.xpos[link2].copy(), tip.copy())

    def frames(self, execution: Execution, plan: Plan, occupancy: np.ndarray,
               caption: str = "") -> Iterator[np.ndarray]:
        """Yields len(execution.q) + hold_frames frames of shape (size, 2·size, 3) uint8."""
        cfg, bins = self.config, occupancy.shape[0]
        up = np.array([0.0, 0.0, cfg.trace_height])
        ghost = [p - 0.5 * up for p in self._pose(execution.goal_q)]  # below the arm, no z-fighting
        trace_px = max(1.0, cfg.trace_width * cfg.size / _VIEW_METRES)
        cells = plan.executed_cells(True)
        base = draw_cspace(occupancy, cells, cfg.size, goal=plan.goal, blocked=plan.blocked_cell)
        frame = None
        for k, q in enumerate(execution.q):
            self.model.geom_rgba[self.arm] = _CONTACT_RGBA if execution.contacts[k] else _ARM_RGBA
            self.data.qpos[self.qpos] = q
            mujoco.mj_forward(self.model, self.data)
            self.renderer.update_scene(self.data, _CAMERA)
            scene = self.renderer.scene
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                scene.flags[flag] = cfg.shadows
            scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
            if cfg.shadows:
                _add_shadow_light(scene)
            _add_geom(scene, mujoco.mjtGeom.mjGEOM_BOX, _FLOOR_RGBA, _FLOOR_HALF, -2 * up)
            _add_segment(scene, ghost[0], ghost[1], cfg.trace_width, _GHOST_RGBA)
            _add_segment(scene, ghost[1], ghost[2], cfg.trace_width, _GHOST_RGBA)
            stride = max(1, k // _MAX_TRACE)
            trace = execution.tip[: k + 1 : stride]
            trace = np.concatenate([trace, execution.tip[k : k + 1]]) if k % stride else trace
            for a, b in zip(trace[:-1], trace[1:]):  # lines: ~10x cheaper than capsules on llvmpipe
                _add_segment(scene, a + up, b + up, trace_px, _TRACE_RGBA,
                             mujoco.mjtGeom.mjGEOM_LINE)
            view = self.renderer.render()
            current = np.floor(np.mod(q, _TWO_PI) / (_TWO_PI / bins)).astype(int)
            panel = base.copy()  # = draw_cspace(..., current=current, q=q), without redrawing
            _paint_cell(panel, current, bins)
            _paint_dot(panel, q)
            hits = int((execution.contacts[: k + 1] > 0).sum())
            text = f"{caption}  {k + 1}/{len(execution.q)}  samples in contact {hits}"
            frame = _caption(np.concatenate([view, panel], axis=1), text.strip())
            yield frame
        for _ in range(cfg.hold_frames):
            yield frame


def _add_shadow_light(scene: mujoco.MjvScene) -> None:
    """Appends a shadow-casting spot light to the scene (visual only)."""
    if scene.nlight >= len(scene.lights):
        return
    light = scene.lights[scene.nlight]
    light.type = mujoco.mjtLightType.mjLIGHT_SPOT
    light.castshadow, light.headlight, light.texid = 1, 0, -1
    for key in ("pos", "dir", "attenuation"):
        getattr(light, key)[:] = _SHADOW_LIGHT[key]
    light.diffuse[:] = _SHADOW_LIGHT["diffuse"]
    light.ambient[:], light.specular[:] = 0.0, 0.0
    for key in ("cutoff", "exponent", "range", "bulbradius", "softness"):
        setattr(light, key, _SHADOW_LIGHT[key])
    scene.nlight += 1


def _caption(frame: np.ndarray, text: str) -> np.ndarray:
    """Writes one line of text at the top left (PIL's default bitmap font)."""
    from PIL import Image, ImageDraw  # local: only video frames need it

    image = Image.fromarray(frame)
    ImageDraw.Draw(image).text(_TEXT_XY, text, fill=_TEXT_RGB)
    return np.asarray(image)


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: int) -> int:
    """Streams frames to an MP4 (imageio's ffmpeg, libx264) or a GIF, chosen by extension.

    Args:
        path: output file ending in .mp4 or .gif.
        frames: (H, W, 3) uint8 each, H and W even.
    Returns:
        The number of frames written.
    """
    import imageio.v2 as imageio  # local: only videos need it

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _VIDEO_SUFFIXES:
        raise ValueError(f"unknown video extension {suffix!r}; choose from {list(_VIDEO_SUFFIXES)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".mp4":  # macro_block_size=1 keeps the exact size (even sizes suit yuv420p)
        writer = imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                                    pixelformat="yuv420p", ffmpeg_log_level="error",
                                    output_params=["-preset", _X264_PRESET])
    else:
        writer = imageio.get_writer(path, mode="I", duration=_MS_PER_S / fps, loop=0)
    count = 0
    with writer:
        for frame in frames:
            writer.append_data(frame)
            count += 1
    return count


def render_video(model: mujoco.MjModel, execution: Execution, plan: Plan, occupancy: np.ndarray,
                 path: str | Path, config: RenderConfig = RenderConfig(), caption: str = "") -> int:
    """Renders an execution to a video file; returns the frame count (samples + hold_frames)."""
    renderer = FrameRenderer(model, config)
    try:
        return write_video(path, renderer.frames(execution, plan, occupancy, caption), config.fps)
    finally:
        renderer.close()
