"""The machinery that runs the method end to end: the run directory and its stages
(:mod:`~torchrl_a2.pipeline.stages`: train, quantize, evaluate, extract, hybrid, report, each
resumable and checked), sweeps of runs (:mod:`~torchrl_a2.pipeline.sweep`) and the command line
(:mod:`~torchrl_a2.pipeline.cli`, ``torchrl-a2``). The top of the import graph: nothing below
imports it.
"""
from .stages import (STAGES, Run, RunDirectoryError, RunLocked, StageMismatch, apply_run_seed, check_output_directory,
                     check_output_file, check_run_directory, config_difference, default_config, load_config,
                     read_run_config, rebuild_report, run_pipeline, run_stage, validate_config)
from .stages import DEFAULT_EXPLAIN, MissingStageOutput, TRAIN_ENTRIES, stage_report  # noqa: F401 - used by the CLI

__all__ = ["Run", "StageMismatch", "RunDirectoryError", "RunLocked", "check_run_directory", "check_output_directory",
           "check_output_file", "config_difference", "read_run_config", "load_config", "default_config",
           "validate_config", "apply_run_seed", "run_pipeline", "run_stage", "rebuild_report", "STAGES"]
