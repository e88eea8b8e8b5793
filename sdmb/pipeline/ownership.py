"""Which profile may write which tree: no flag lets one profile write over another's outputs.

`sdmb.core.layout.Paths` says where a profile's tree is; `--root` (CLI) and `root=` (Snakemake) may move
it anywhere. This module refuses the places that belong to someone else:

- the frozen profile's tree (the repository root's data/, checkpoints/, results/, paper/), which
  only the frozen profile writes, with its documented command `snakemake --cores 2 results/tables.md`;
- another declared profile's `out/<profile>/`;
- any tree whose records (results/artifacts.json, results/manifest.json) say another profile made it.
"""

from __future__ import annotations

import json
from pathlib import Path

from sdmb.core.errors import UserError
from sdmb.core.layout import Paths

FROZEN_FOLDERS = ("data", "checkpoints", "results", "paper")
RECORDS = ("artifacts.json", "manifest.json")  # under results/; each holds the "profile" that wrote the tree


def check_owner(params: dict, profile_name: str, paths: Paths) -> None:
    """Raise a UserError unless `profile_name` may write the tree `paths`."""
    own = Paths.for_profile(params, profile_name).root  # first: it checks params.yaml's paths
    root, frozen_name = paths.root.resolve(), params["paths"]["frozen_profile"]
    frozen = Paths.for_profile(params, frozen_name).root.resolve()
    fix = f"drop --root (Snakemake: root=) so that it writes its own tree {own}, or choose a new folder"
    if root == frozen and profile_name != frozen_name:
        raise UserError(f"{paths.root} is the tree of the frozen profile '{frozen_name}', which profile "
                        f"'{profile_name}' may not write: {fix}.")
    for folder in FROZEN_FOLDERS:
        if root.is_relative_to(frozen / folder):
            raise UserError(f"{paths.root} lies inside {folder}/ of the frozen profile '{frozen_name}', "
                            f"whose outputs are committed: {fix}.")
    for other in set(params.get("profiles") or {}) - {profile_name, frozen_name}:
        theirs = Paths.for_profile(params, other).root
        if root.is_relative_to(theirs.resolve()):
            raise UserError(f"{paths.root} lies in the tree of profile '{other}' ({theirs}), which profile "
                            f"'{profile_name}' may not write: {fix}.")
    for record in RECORDS:
        maker = _maker(paths.results / record)
        if maker not in (None, profile_name):
            raise UserError(f"{paths.root} holds the outputs of profile '{maker}' ({paths.results / record} says so), "
                            f"which profile '{profile_name}' may not write: {fix}.")


def _maker(record: Path) -> str | None:
    """The profile a tree's record names, or None where there is no readable record."""
    try:
        data = json.loads(record.read_text())
    except (OSError, ValueError):
        return None
    return data.get("profile") if isinstance(data, dict) and isinstance(data.get("profile"), str) else None
