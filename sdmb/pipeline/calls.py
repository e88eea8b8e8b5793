"""The Snakefile called from Python, for one profile's tree: what `sdmb reproduce` and `sdmb resume` run.

Each call is the README's own `snakemake` command with the profile (and the tree's root) as its
config, so the package adds no way of making an output: only which targets, and in what order.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from sdmb.core.errors import UserError


class Pipeline:
    """`snakemake` and `sdmb` for one profile's tree; a failed call ends in one sentence saying how to go on."""

    def __init__(self, params_file: str, profile: str, root: str | Path | None, cores: int):
        root = None if root is None else str(root)
        self.command = ["snakemake", "--cores", str(cores)]
        self.config = ["--configfile", params_file, "--config", f"profile={profile}",
                       *([f"root={root}"] if root is not None else [])]
        self.sdmb = [sys.executable, "-m", "sdmb.cli", "--params", params_file, "--profile", profile,
                     *(["--root", root] if root is not None else [])]

    def __call__(self, targets: list[Path] = (), *, on_failure: str) -> None:
        """Runs the targets (none: the profile's own target, its tables and appendix)."""
        command = [*self.command, *map(str, targets), *self.config]  # --config takes every word after it
        print("sdmb: " + " ".join(command), file=sys.stderr)
        if subprocess.run(command).returncode:
            raise UserError(on_failure)

    def tables_so_far(self) -> None:
        """The tables of the runs recorded so far (the others listed as missing), for a commit between sessions;
        made outside Snakemake, so never recorded: the profile's own call makes its tables once all runs are in."""
        if subprocess.run([*self.sdmb, "tables"]).returncode:
            raise UserError("the tables of the runs made so far failed: see the message above; the runs stay recorded.")
