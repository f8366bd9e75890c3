"""Command-line plumbing shared by the entry points: config file resolution and flags."""

from __future__ import annotations

import sys
from pathlib import Path

EXPERIMENTS_DIR = Path(__file__).resolve().parent


def resolve_config_argv(argv: list[str]) -> list[str]:
    """Rewrites `--config NAME` so a bare file name resolves to the file under `experiments/`.

    `--config urban.py` and `--config=urban.py` both work from any directory; a path that exists
    is kept as it is. An unknown name stops with a message listing the configs available.
    """
    out = list(argv)
    for i, arg in enumerate(out):
        if arg == "--config" and i + 1 < len(out):
            out[i + 1] = _resolve(out[i + 1])
        elif arg.startswith("--config="):
            out[i] = "--config=" + _resolve(arg.split("=", 1)[1])
    return out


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
    return "def get_config" in path.read_text()
