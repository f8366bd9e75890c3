"""CONTRIBUTING.md's layout matches the tree: every path it lists exists, every module is listed."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LISTED = ("jax_interp_drive", "experiments", "benchmarks")   # every .py below these is listed
ENTRY = re.compile(r"(?P<indent> *)(?P<name>[\w.-]+/?)(?: {2,}\S.*)?")


def layout_paths(text: str) -> list[str]:
    """The paths of the ```-block under '## Layout': one entry a line, two spaces a level."""
    block = text.split("## Layout\n```\n", 1)[1].split("```", 1)[0]
    parents: list[str] = []                      # the directory at each level above the line
    paths = []
    for number, line in enumerate(block.splitlines(), 1):
        match = ENTRY.fullmatch(line)
        depth = len(match["indent"]) // 2 if match else -1
        if not match or len(match["indent"]) % 2 or depth > len(parents):
            raise ValueError(f"layout line {number} is not 'NAME  description' at a level: {line!r}")
        del parents[depth:]
        paths.append(("".join(parents) + match["name"]).rstrip("/"))
        if match["name"].endswith("/"):
            parents.append(match["name"])
    return paths


def layout_problems(text: str, root: Path) -> list[str]:
    """What is stale in the layout: listed paths that do not exist, modules that are not listed."""
    paths = layout_paths(text)
    missing = [f"{p} is listed but does not exist" for p in paths if not (root / p).exists()]
    modules = sorted(str(f.relative_to(root)) for top in LISTED for f in (root / top).rglob("*.py")
                     if f.name != "__init__.py")
    unlisted = [f"{m} is not listed" for m in modules if m not in paths]
    return missing + unlisted


def test_layout_matches_the_tree():
    assert layout_problems((ROOT / "CONTRIBUTING.md").read_text(), ROOT) == []


def test_a_stale_layout_is_caught(tmp_path):
    (tmp_path / "jax_interp_drive" / "envs").mkdir(parents=True)
    for name in ("jax_interp_drive/config.py", "jax_interp_drive/envs/town.py",
                 "jax_interp_drive/envs/__init__.py", "jax_interp_drive/envs/new.py"):
        (tmp_path / name).write_text("")
    text = ("## Layout\n```\njax_interp_drive/  the library\n  config.py  configs\n  envs/\n"
            "    town.py  roads\n    gone.py  removed since\n  logger.py  metrics\n```\n")
    assert layout_problems(text, tmp_path) == [
        "jax_interp_drive/envs/gone.py is listed but does not exist",
        "jax_interp_drive/logger.py is listed but does not exist",
        "jax_interp_drive/envs/new.py is not listed"]


@pytest.mark.parametrize("line", ["   odd.py  three spaces", "    below.py  nothing is below a file",
                                  "      deep.py  two levels down", "two words here"])
def test_a_layout_line_out_of_the_tree_is_refused(line):
    text = f"## Layout\n```\ntop/  a folder\n  file.py  a file\n{line}\n```\n"
    assert layout_paths(text.replace(line, "  other.py  a file")) == ["top", "top/file.py", "top/other.py"]
    with pytest.raises(ValueError, match="layout line 3 is not"):
        layout_paths(text)
