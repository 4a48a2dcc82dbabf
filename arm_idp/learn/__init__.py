"""Training, behind `python -m arm_idp.train`: the config (config), its flags and a resume's
config (flags), the check before training (resolve), the process group and random state (dist),
the loop (loop), what a run prints (report) and its folder's life (rundir)."""
from arm_idp.learn.config import (DEFAULT_EPOCHS, SCHEDULES, STAGES, TRAIN_OPTS, TrainConfig,
                                  check_mapper, check_planner, flag, format_opts, mapper_kwargs,
                                  parse_opts, planner_kwargs, runs_config_from)
from arm_idp.learn.dist import Dist, barrier, init_distributed, rng_state, set_rng_state
from arm_idp.learn.flags import (RESUME_MAY_CHANGE, add_train_args, changed_flags,
                                 config_from_args, config_from_argv, given_fields, resumed_config)
from arm_idp.learn.loop import (DIVERGED_EXIT, Diverged, TrainingError, make_optimizer, train,
                                train_epoch)
from arm_idp.learn.report import epoch_summary, plan_text, stage_plan, unconverged_warning
from arm_idp.learn.resolve import ConfigError, resolve
from arm_idp.learn.rundir import RUNS_DIR, run_folder

__all__ = [
    "ConfigError", "resolve", "DEFAULT_EPOCHS", "SCHEDULES", "STAGES", "TRAIN_OPTS", "TrainConfig",
    "check_mapper", "check_planner", "flag", "format_opts", "RESUME_MAY_CHANGE", "add_train_args",
    "changed_flags", "config_from_args", "config_from_argv", "given_fields", "resumed_config",
    "RUNS_DIR", "run_folder", "mapper_kwargs", "parse_opts", "planner_kwargs", "runs_config_from",
    "Dist", "barrier", "init_distributed", "rng_state", "set_rng_state", "DIVERGED_EXIT",
    "Diverged", "TrainingError", "make_optimizer", "train", "train_epoch", "epoch_summary",
    "plan_text", "stage_plan", "unconverged_warning",
]
