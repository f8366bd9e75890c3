"""Train an agent: `python -m experiments.run --config urban.py [--config.train.total_steps=N]`.

`--resume RUN_DIR` continues an interrupted run from its latest checkpoint (with the run's saved
config, or with `--config` if given, which must describe the same model).
"""

from __future__ import annotations

import sys

from absl import app, flags, logging
from ml_collections import config_flags

from experiments.cli import resolve_config_argv

_CONFIG = config_flags.DEFINE_config_file("config", None, "experiment config file (under experiments/ or a path)")
_RESUME = flags.DEFINE_string("resume", None, "run directory to resume from its latest checkpoint")
_RUN_DIR = flags.DEFINE_string("run_dir", None, "run directory for a new run (default: a new one "
                               "under config.train.log_dir)")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)   # Orbax logs every checkpoint step at INFO
    from jax_interp_drive import training

    if _RESUME.value:
        config = _CONFIG.value if _CONFIG.value is not None else training.load_config(_RESUME.value)
        trainer = training.Trainer(config, run_dir=_RESUME.value, resume=True)
    elif _CONFIG.value is None:
        raise app.UsageError("--config is required (e.g. --config urban.py)")
    else:
        trainer = training.Trainer(_CONFIG.value, run_dir=_RUN_DIR.value)
    print(f"run directory: {trainer.run_dir}")
    summary = trainer.run()
    print("final evaluation: " + ", ".join(f"{k}={v:.4g}" for k, v in summary.items()))


if __name__ == "__main__":
    sys.argv = resolve_config_argv(sys.argv)
    app.run(main)
