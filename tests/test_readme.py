"""The README a new user reads top to bottom: its four commands first, short, and every link it gives resolves."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
USER_COMMANDS = ('pip install -c requirements.lock -e ".[test]"', "snakemake --cores 2 results/tables.md",
                 "dvc repro", "pytest")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _readme() -> str:
    return (ROOT / "README.md").read_text()


def test_the_four_user_commands_open_the_readme_in_order():
    top = [line.split("#")[0].strip() for line in _readme().splitlines()[:20] if line.startswith("    ")]
    assert top[:4] == list(USER_COMMANDS)


def test_the_readme_stays_short_and_the_rest_is_in_docs():
    assert len(_readme().splitlines()) <= 170, "move reference material to docs/ (docs/USAGE.md)"


def test_every_relative_link_of_the_readme_and_the_usage_guide_resolves():
    for doc in (ROOT / "README.md", ROOT / "docs" / "USAGE.md"):
        missing = [target for target in LINK.findall(doc.read_text())
                   if "://" not in target and not (doc.parent / target).exists()]
        assert missing == [], f"{doc.name} links to nothing: {missing}"
