"""Fixtures shared by the test files: one tiny training run, trained once per session."""

from pathlib import Path
from typing import Any, NamedTuple

import pytest

from jax_interp_drive import training
from tiny import tiny_config


class FinishedRun(NamedTuple):
    run_dir: Path
    summary: dict            # its final evaluation
    state: Any               # the agent state it ended with (for resumed runs to compare with)


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory) -> FinishedRun:
    """The tiny config (tests/tiny.py) trained to its 40 steps: checkpoints at 20 and 40."""
    trainer = training.Trainer(tiny_config(tmp_path_factory.mktemp("runs")))
    summary = trainer.run()
    trainer.close()
    return FinishedRun(trainer.run_dir, summary, trainer.state)
