"""The docs match the code: CONTRIBUTING.md's layout is the tree, and every config field, file
path, module and config file that README.md, CONTRIBUTING.md and docs/training.md name exists."""

import re
from pathlib import Path

import ml_collections
import pytest

ROOT = Path(__file__).resolve().parents[1]
LISTED = ("jax_interp_drive", "experiments", "benchmarks")   # every .py below these is listed
ENTRY = re.compile(r"(?P<indent> *)(?P<name>[\w.-]+/?)(?: {2,}\S.*)?")
DOCS = ("README.md", "CONTRIBUTING.md", "docs/training.md")
ROOTS = ("jax_interp_drive", "experiments", "benchmarks", "tests", "docs")   # repository paths start here
SOURCE = (".py", ".sh", ".cc")                  # a bare file name with these suffixes names a file of the tree
OUTPUTS = (".json", ".jsonl", ".png", ".svg", ".mp4", ".csv", ".md")   # suffixes of what runs write
REFUSED = {"train.bogus"}                       # the docs' example of a field the config refuses
GENERATED = {"docs/results.md": "experiments/results.py"}   # written by that module, may be absent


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


def named(text: str) -> dict[str, set[str]]:
    """What a markdown text names: config fields (``--config.X=``, ``--set X=`` and dotted
    words in backticks), repository paths (links, and words in backticks or commands that start
    at one of ROOTS), bare source file names, ``python -m`` modules and ``--config`` files."""
    spans = re.findall(r"`([^`\n]+)`", text)
    words = [w.rstrip(".,:;)") for span in spans for w in re.split(r"[\s()\[\],=|+]+", span) if w]
    fields = set(re.findall(r"--config\.([\w.]+)", text)) | set(re.findall(r"--set ([\w.]+)=", text))
    fields |= {w for w in words if re.fullmatch(r"[a-z_]\w*(\.\w+)+", w) and not w.endswith(SOURCE + OUTPUTS)}
    links = {t.split("#")[0] for t in re.findall(r"\]\(([^)\s]+)\)", text)
             if not t.startswith(("http://", "https://", "#"))}
    commands = re.findall(r"python3?(?:\.\d+)? (?!-)(\S+\.py)", text)
    paths = links | {w for w in words + commands if w.split("/")[0] in ROOTS and "/" in w and "<" not in w
                     and not any(part.isupper() for part in w.split("/"))}   # not a placeholder (NAME)
    return {"fields": fields, "paths": {p.rstrip("/") for p in paths},
            "files": {w for w in words if "/" not in w and w.endswith(SOURCE)},
            "modules": set(re.findall(r"python -m ([\w.]+)", text)),
            "configs": set(re.findall(r"--config (?!NAME)(\S+)", text))}


def has_field(config: ml_collections.ConfigDict, field: str) -> bool:
    node = config
    for part in field.split("."):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            return False
        node = node[part]
    return True


def named_problems(text: str, root: Path, config: ml_collections.ConfigDict) -> list[str]:
    """What a text names that does not exist in the tree at ROOT or in CONFIG."""
    names = named(text)
    tree = {f.name for top in ROOTS if (root / top).is_dir() for f in (root / top).rglob("*")}
    problems = [f"config field {f} does not exist" for f in sorted(names["fields"])
                if f.split(".")[0] in config and f not in REFUSED and not has_field(config, f)]
    problems += [f"path {p} does not exist" for p in sorted(names["paths"]) if not (root / p).exists()
                 and not (p in GENERATED and (root / GENERATED[p]).exists())]
    problems += [f"file {f} does not exist" for f in sorted(names["files"]) if f not in tree]
    problems += [f"module {m} does not exist" for m in sorted(names["modules"])
                 if m.split(".")[0] in ROOTS and not (root / (m.replace(".", "/") + ".py")).exists()]
    problems += [f"config file {c} does not exist" for c in sorted(names["configs"])
                 if not (root / "experiments" / c).exists() and not (root / c).exists()]
    return problems


@pytest.mark.parametrize("doc", DOCS)
def test_what_the_docs_name_exists(doc):
    from experiments import urban
    assert named_problems((ROOT / doc).read_text(), ROOT, urban.get_config()) == []


def test_a_renamed_field_or_path_is_caught(tmp_path):
    (tmp_path / "experiments").mkdir()
    for name in ("experiments/run.py", "experiments/urban.py"):
        (tmp_path / name).write_text("")
    config = ml_collections.ConfigDict({"train": {"total_steps": 1, "actors": {"backend": "inline"}},
                                        "env": {"sensors": {"image_size": 64}}})
    text = ("Run `python -m experiments.run --config urban.py --config.train.total_step=9` or\n"
            "```bash\npython -m experiments.gone --config cpu.py --config.train.actors.backend=ray\n```\n"
            "with `env.sensors.image_size`, `env.sensors.size=32`, `train.bogus`, `run.py` and `gone.py`,\n"
            "`experiments/urban.py: get_config()`, [a link](experiments/old.py), `jax.jit`, `config.json`.\n")
    assert named_problems(text, tmp_path, config) == [
        "config field env.sensors.size does not exist",
        "config field train.total_step does not exist",
        "path experiments/old.py does not exist",
        "file gone.py does not exist",
        "module experiments.gone does not exist",
        "config file cpu.py does not exist"]
