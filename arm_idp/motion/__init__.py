"""Execute C-space plans in MuJoCo: cell path -> joint motion -> contacts, clearance, video.

A plan's cells (docs/spec.md §3-§4) become unwrapped joint waypoints at cell centres (path), a
dense interpolation executed on the scene's stored MJCF kinematically or with the position
actuators and `mj_step` (execution), reports and executed success on a split (evaluation), and
MP4 / GIF videos (video). Callers import the public names from here.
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
    "replay_video", "report", "report_line", "summarize", "summary_line", "unwrap_path",
    "write_video",
]
