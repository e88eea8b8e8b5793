"""docs/ARCHITECTURE.md kept true: its module map is the package's modules, its metrics.json schema a real one's keys."""

from __future__ import annotations

import ast
import graphlib
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"


def _section(title: str) -> str:
    text = ARCHITECTURE.read_text()
    start = text.index(f"\n## {title}")
    end = text.find("\n## ", start + 1)
    return text[start:end if end != -1 else None]


def test_the_module_map_lists_every_module_and_only_those():
    listed = re.findall(r"^\| `([\w/]+\.py)` \|", _section("Modules"), flags=re.MULTILINE)
    on_disk = {p.relative_to(ROOT).as_posix() for package in ("sdmb", "baselines") for p in (ROOT / package).rglob("*.py")}
    assert len(listed) == len(set(listed)), "a module has two rows"
    assert sorted(on_disk - set(listed)) == [], "modules without a row in docs/ARCHITECTURE.md"
    assert sorted(set(listed) - on_disk) == [], "rows of docs/ARCHITECTURE.md for no module"


def test_the_metrics_schema_names_every_key_a_real_metrics_json_has():
    schema = _section("metrics.json")
    path = sorted(ROOT.glob("results/runs/*/sdmb/seed0/metrics.json"))[0]
    metrics = json.loads(path.read_text())
    keys = {*metrics, *metrics["protocol"], *metrics["train"], *metrics["dataset"], *metrics["evaluations"][0]}
    keys.add("max_episode_steps")  # protocol's, only where a profile caps evaluation episodes (none of the frozen runs)
    assert sorted(k for k in keys if f'"{k}"' not in schema) == [], f"keys of {path} missing from the schema"


# The names of sdmb.core.layout's tree. A study report's folder has a figures/ of its own
# (sdmb/reports/sensitivity.py), which is not the tree's, so "figures" is not among them.
LAYOUT_NAMES = {"runs", "data", "behaviour", "checkpoints", "results", "paper", "stamps", "logs", "plots", "studies",
                "metrics.json", "energy.json", "dataset.json", "model.pt", "history.json", "training.json",
                "tables.md", "tables.csv", "runs.csv", "manifest.json", "summary.json", "availability.json", "appendix.tex"}
# The modules that read or write a profile's tree through sdmb.core.layout.Paths, as docs/ARCHITECTURE.md's "Layout" says.
LAYOUT_READERS = ("sdmb/reports/*.py", "sdmb/pipeline/stages.py", "sdmb/pipeline/reproduce.py", "sdmb/pipeline/timings.py", "sdmb/pipeline/jobs.py",
                  "sdmb/pipeline/freshness.py", "sdmb/pipeline/dvc_stages.py", "sdmb/pipeline/adopt.py")


def _spelled_paths(path: Path) -> list[str]:
    """Where a module builds a path of the layout itself: `x / "metrics.json"` or `x.glob("*/*/seed*/metrics.json")`."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        parts = []
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            parts = [side.value for side in (node.left, node.right) if isinstance(side, ast.Constant)]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") in ("glob", "rglob") and node.args:
            pattern = node.args[0]
            parts = pattern.value.split("/") if isinstance(pattern, ast.Constant) and isinstance(pattern.value, str) else []
        found += [f"{path.relative_to(ROOT)}:{node.lineno}: {part}" for part in parts if part in LAYOUT_NAMES]
    return found


def test_paths_is_the_one_authority_on_the_layout():
    modules = sorted({p for pattern in LAYOUT_READERS for p in ROOT.glob(pattern)})
    assert modules, "no module matched"
    assert [hit for module in modules for hit in _spelled_paths(module)] == [], \
        "spelled by hand: ask sdmb.core.layout.Paths (add a method there if the path is missing)"


# The folders in the order the data flow through them: a module may import its own folder and those
# before it, never one after (docs/ARCHITECTURE.md, "Folders"). The CLI (sdmb/cli.py) is the roof.
FOLDERS = ("sdmb/core", "sdmb/data", "sdmb/models", "baselines", "sdmb/method", "sdmb/running", "sdmb/reports",
           "sdmb/pipeline", "sdmb")


def _folder(module: str) -> str:
    parts = module.split(".")
    return f"sdmb/{parts[1]}" if parts[0] == "sdmb" and len(parts) > 1 and (ROOT / "sdmb" / parts[1]).is_dir() \
        else parts[0]


def _imports(path: Path):
    """Every import of the package in a module, at its top or inside a function."""
    for node in ast.walk(ast.parse(path.read_text())):
        names = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)] \
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else \
            [alias.name for alias in node.names] if isinstance(node, ast.Import) else []  # a name may be a module
        for name in names:
            if name.split(".")[0] in ("sdmb", "baselines"):
                yield node.lineno, name


def test_imports_run_one_way_between_the_folders():
    rank = {folder: i for i, folder in enumerate(FOLDERS)}
    modules = [p for p in (ROOT / "sdmb").rglob("*.py")] + [p for p in (ROOT / "baselines").glob("*.py")]
    assert {p.parent.relative_to(ROOT).as_posix() for p in modules} == set(FOLDERS), "a folder missing from FOLDERS"
    backwards = [f"{p.relative_to(ROOT)}:{line} imports {name}" for p in modules for line, name in _imports(p)
                 if name not in ("sdmb", "baselines") and
                 rank[_folder(name)] > rank[p.parent.relative_to(ROOT).as_posix()]]
    assert backwards == [], "an import against the folders' order (move the code down, or the module up)"


def test_no_import_cycle_even_counting_the_imports_inside_functions():
    """Then no import inside a function is there to break a cycle: each one only defers a heavy library."""
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
               for package in ("sdmb", "baselines") for p in (ROOT / package).rglob("*.py")}
    graph = {name: {imported for _, imported in _imports(path) if imported in modules and imported != name
                    and not name.startswith(imported + ".")} for name, path in modules.items()}
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError, naming the cycle
