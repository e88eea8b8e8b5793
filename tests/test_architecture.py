"""docs/ARCHITECTURE.md kept true: its module map is the package's modules, its metrics.json schema a real one's keys."""

from __future__ import annotations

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
