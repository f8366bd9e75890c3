"""Train an agent: `python -m experiments.run --config urban.py [--config.train.total_steps=N]`.

`--resume RUN_DIR` continues a stopped run from its newest valid checkpoint, with the run's saved
config (or `--config` if given); `--config.<field>=value` overrides apply to either, and fields that
cannot change on resume are refused by name (`resume.RESUMABLE`). A run stopped before its first
checkpoint restarts from step 0; a finished one says so. SIGINT / SIGTERM in the training loop
checkpoint and exit with 128 + the signal, a second one exits at once, and one during start-up or
restore exits at once (`signals.StopSignals`); every bad input or fault stops with one line naming it.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from absl import app, flags, logging
from ml_collections import config_flags

from experiments.cli import override_error, resolve_config_argv

_CONFIG = config_flags.DEFINE_config_file("config", None, "experiment config file (under experiments/ or a path)")
_RESUME = flags.DEFINE_string("resume", None, "run directory to resume from its latest checkpoint")
_RUN_DIR = flags.DEFINE_string("run_dir", None, "run directory for a new run (default: a new one "
                               "under config.train.log_dir)")


def one_line(error: Exception) -> str:
    """The message of ``error``; where it is a traceback (a config file that failed to load),
    the message of the exception it shows first."""
    raised = [line.split(": ", 1)[1] for line in str(error).splitlines()
              if re.match(r"^\w+(Error|Exception): ", line)]
    return raised[0] if raised else str(error)


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing, every failure as one line (a config override's names its field)."""
    try:
        return flags.FLAGS(argv)
    except flags.Error as error:
        sys.exit(f"error: {one_line(error)}")
    except (AttributeError, KeyError) as error:      # ml_collections: an unknown override field
        sys.exit(f"error: {override_error(argv, error)}")
    except Exception as error:                          # e.g. --resume of a directory without a run
        sys.exit(f"error: {error}")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)   # Orbax logs every checkpoint step at INFO
    if _CONFIG.value is None:
        raise app.UsageError("--config is required (e.g. --config urban.py)")
    from jax_interp_drive import signals, training

    with signals.StopSignals(stage="during start-up or restore, before the first step"):
        _train(training)


def _train(training) -> None:
    """Builds (or restores) the run and trains it; every fault ends in one line."""
    try:
        is_run_dir = _RESUME.value and (Path(_RESUME.value) / training.CONFIG_FILE).exists()
        if is_run_dir and not training.has_checkpoint(_RESUME.value):
            print(f"no checkpoint in {_RESUME.value} yet (stopped before its first one): "
                  f"restarting it from step 0", flush=True)
            trainer = training.Trainer(_CONFIG.value, run_dir=_RESUME.value)
        elif _RESUME.value:
            trainer = training.Trainer(_CONFIG.value, run_dir=_RESUME.value, resume=True)
        else:
            trainer = training.Trainer(_CONFIG.value, run_dir=_RUN_DIR.value)
    except (ValueError, OSError) as error:    # a bad config, run dir or checkpoint (config_flags
        sys.exit(f"error: {one_line(error)}")  # reports a config file that failed to load as OSError)
    print(f"run directory: {trainer.run_dir}", flush=True)
    try:
        summary = trainer.run()
    except training.Interrupted as stop:                  # checkpointed; the resume line printed
        sys.exit(stop.exit_code)
    except (FloatingPointError, training.CheckpointError) as error:   # diverged, or a checkpoint
        sys.exit(f"error: {error}")                       # not written; the latest one is valid
    finally:
        trainer.close()
    print("final evaluation: " + ", ".join(f"{k}={v:.4g}" for k, v in summary.items()))


if __name__ == "__main__":
    sys.argv = resolve_config_argv(sys.argv)
    app.run(main, flags_parser=parse_flags)
