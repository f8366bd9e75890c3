"""Command-line plumbing shared by the entry points: config file resolution, flag errors.

This file is also the config file `--resume RUN_DIR` loads when no `--config` is given
(`get_config(run_dir)`: the run's saved config), so `--config.<field>=value` overrides apply to it.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

EXPERIMENTS_DIR = Path(__file__).resolve().parent


def get_config(run_dir: str):
    """The resolved config saved with the run in `run_dir`."""
    from jax_interp_drive import training

    return training.load_config(run_dir)


def resolve_config_argv(argv: list[str]) -> list[str]:
    """Rewrites `--config NAME` so a bare file name resolves to the file under `experiments/`.

    `--config urban.py` and `--config=urban.py` both work from any directory; a path that exists
    is kept as it is. An unknown name stops with a message listing the configs available. With
    `--resume RUN_DIR` and no `--config`, the run's saved config is loaded as `--config`.
    """
    out = list(argv)
    resume = None
    for i, arg in enumerate(out):
        if arg == "--config" and i + 1 < len(out):
            out[i + 1] = _resolve(out[i + 1])
        elif arg.startswith("--config="):
            out[i] = "--config=" + _resolve(arg.split("=", 1)[1])
        elif arg == "--resume" and i + 1 < len(out):
            resume = out[i + 1]
        elif arg.startswith("--resume="):
            resume = arg.split("=", 1)[1]
    if resume and not any(arg == "--config" or arg.startswith("--config=") for arg in out):
        out.insert(1, f"--config={Path(__file__).resolve()}:{resume}")   # before any override
    return out


def override_error(argv: list[str], error: Exception) -> str:
    """One line for a failed `--config.<field>=value` override: the first unknown field, by path."""
    config = _load_config(argv)
    for arg in argv:
        if not arg.startswith("--config.") or config is None:
            continue
        path = arg[len("--config."):].split("=", 1)[0]
        node, walked = config, []
        for key in path.split("."):
            if not hasattr(node, "keys") or key not in node:
                known = ", ".join(sorted(node.keys())) if hasattr(node, "keys") else "none: a value"
                where = ".".join(walked) or "the config"
                return f"unknown config field '{path}' (fields of {where}: {known})"
            node, walked = node[key], walked + [key]
    return f"bad --config override: {type(error).__name__}: {error}"


def _load_config(argv: list[str]):
    """The config `--config PATH[:PARAM]` in `argv` names (None if it cannot be loaded)."""
    spec = next((argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg == "--config"), None)
    spec = spec or next((arg.split("=", 1)[1] for arg in argv if arg.startswith("--config=")), None)
    if spec is None:
        return None
    try:
        return load_config_file(spec)
    except Exception:
        return None


def load_config_file(spec: str):
    """The config of `PATH[:PARAM]` (a bare file name resolves under `experiments/`)."""
    path, _, param = _resolve(spec).partition(":")
    module_spec = importlib.util.spec_from_file_location("_experiment_config", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module.get_config(param) if param else module.get_config()


def _resolve(spec: str) -> str:
    path, sep, param = spec.partition(":")
    if Path(path).exists():
        return spec
    candidate = EXPERIMENTS_DIR / path
    if candidate.exists():
        return str(candidate) + sep + param
    known = sorted(p.name for p in EXPERIMENTS_DIR.glob("*.py") if _is_config(p))
    sys.exit(f"config file '{path}' not found (configs in experiments/: {', '.join(known)})")


def _is_config(path: Path) -> bool:
    """Whether `path` defines a top-level `get_config()` callable without arguments."""
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.FunctionDef) and node.name == "get_config":
            return len(node.args.args) == len(node.args.defaults)
    return False
