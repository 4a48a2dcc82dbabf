"""Execute C-space plans in MuJoCo: cell path -> joint motion -> contacts, clearance, video.

A plan is a path of C-space cells (docs/spec.md §3-§4). It becomes joint waypoints at cell centres, unwrapped
so every step moves one joint by ±Δ (the 0/2π seam is crossed the short way), then a dense
interpolation that is executed on the scene's stored MJCF, either kinematically (set `qpos`, run
kinematics and collision) or dynamically (drive the position actuators with `mj_step`).

    path        cell path -> unwrapped joint waypoints, dense samples, min-jerk reference;
                greedy policy rollout (`Plan`, `plan_path`, `expert_actions`)
    execution   `MotionConfig`, `load_model`, kinematic / dynamic execution -> `Execution`
                (MuJoCo contacts, clearance, tracking)
    evaluation  per-scene `report`, `summarize`, `replay_sample`, `evaluate_executed`
                (executed success on a dataset split), their lines (`outcome`, `report_line`,
                `summary_line`)
    video       `RenderConfig`, C-space panel, `FrameRenderer`, MP4 / GIF writing under a
                temporary name (`arm_idp.config.replace_when_done`)

Callers import the public names from here (`from arm_idp.motion import execute_plan`).
"""
from arm_idp.motion.evaluation import (
    ActionsFn,
    evaluate_executed,
    outcome,
    replay_sample,
    replay_video,
    report,
    report_line,
    summarize,
    summary_line,
)
from arm_idp.motion.execution import (
    Execution,
    MotionConfig,
    actuator_gains,
    execute_dynamic,
    execute_kinematic,
    execute_plan,
    load_model,
)
from arm_idp.motion.path import (
    Plan,
    expert_actions,
    interpolate,
    min_jerk_reference,
    plan_path,
    unwrap_path,
)
from arm_idp.motion.video import (
    GL_HINT,
    FrameRenderer,
    GLUnavailableError,
    RenderConfig,
    draw_cspace,
    gif_durations,
    render_video,
    write_video,
)

__all__ = [
    "GL_HINT", "ActionsFn", "Execution", "FrameRenderer", "GLUnavailableError", "MotionConfig",
    "Plan", "RenderConfig", "actuator_gains", "draw_cspace", "evaluate_executed", "execute_dynamic",
    "execute_kinematic", "execute_plan", "expert_actions", "gif_durations", "interpolate",
    "load_model", "min_jerk_reference", "outcome", "plan_path", "render_video", "replay_sample",
    "replay_video",
    "report", "report_line", "summarize", "summary_line", "unwrap_path", "write_video",
]
