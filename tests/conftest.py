"""Fixtures shared by the test files: one tiny training run, trained once per run of the suite;
and a compilation cache for that run.

Many tests build their own agent from the same tiny configs, so XLA compiled the same programs
over and over, and so did the command-line runs that tests start as subprocesses. The suite
therefore shares one JAX persistent compilation cache with them, in a fresh temporary directory
per run (nothing carries over between runs of the suite); set
JID_TEST_COMPILATION_CACHE=0 to compile everything afresh.

The programs of the tests are tiny and compiled once each, so XLA compiles them without LLVM's
optimisation passes (``--xla_backend_optimization_level=0``: the agent's init, for one, compiles
in 7 s instead of 20 s on a 2-core machine); set JID_TEST_XLA_OPT=1 to test the optimised build
as users run it.
"""

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

if os.environ.get("JID_TEST_XLA_OPT", "0") == "0":  # before JAX starts its backend
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402
import pytest

from jax_interp_drive import training
from tiny import tiny_config


def pytest_configure(config):
    if os.environ.get("JID_TEST_COMPILATION_CACHE", "1") == "0":
        return
    cache_dir = tempfile.mkdtemp(prefix="jid-test-xla-cache-")
    config.add_cleanup(lambda: shutil.rmtree(cache_dir, ignore_errors=True))
    settings = {"jax_compilation_cache_dir": cache_dir,
                "jax_persistent_cache_min_compile_time_secs": 0.0,
                "jax_persistent_cache_min_entry_size_bytes": -1}
    for name, value in settings.items():
        jax.config.update(name, value)
        os.environ[name.upper()] = str(value)  # the CLI runs that tests start as subprocesses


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
