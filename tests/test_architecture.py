"""docs/ARCHITECTURE.md kept true: its module map is the package's modules, its metrics.json schema a real one's keys."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
PACKAGES = ("sdmb", "sdmb/reports", "baselines")


def _section(title: str) -> str:
    text = ARCHITECTURE.read_text()
    start = text.index(f"\n## {title}")
    end = text.find("\n## ", start + 1)
    return text[start:end if end != -1 else None]


def test_the_module_map_lists_every_module_and_only_those():
    listed = re.findall(r"^\| `([\w/]+\.py)` \|", _section("Modules"), flags=re.MULTILINE)
    on_disk = {p.relative_to(ROOT).as_posix() for package in PACKAGES for p in (ROOT / package).glob("*.py")}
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


# The names of sdmb.layout's tree. A study report's folder has a figures/ of its own
# (sdmb/reports/sensitivity.py), which is not the tree's, so "figures" is not among them.
LAYOUT_NAMES = {"runs", "data", "behaviour", "checkpoints", "results", "paper", "stamps", "logs", "plots", "studies",
                "metrics.json", "energy.json", "dataset.json", "model.pt", "history.json", "training.json",
                "tables.md", "tables.csv", "runs.csv", "manifest.json", "summary.json", "availability.json", "appendix.tex"}
# The modules that read or write a profile's tree through sdmb.layout.Paths, as docs/ARCHITECTURE.md's "Layout" says.
LAYOUT_READERS = ("sdmb/reports/*.py", "sdmb/pipeline.py", "sdmb/reproduce.py", "sdmb/timings.py", "sdmb/jobs.py",
                  "sdmb/freshness.py", "sdmb/dvc_stages.py")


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
        "spelled by hand: ask sdmb.layout.Paths (add a method there if the path is missing)"
