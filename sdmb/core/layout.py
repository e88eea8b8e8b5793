"""Where every artifact of a profile lives: the one place that decides the layout.

The frozen profile (params.yaml `paths.frozen_profile`, the default `mujoco`) owns the
repository root, because its outputs are committed and DVC-tracked:

    data/<task>/                                    Minari datasets + dataset.json
    data/behaviour/<domain>/                        behaviour policies of generated datasets
    checkpoints/<task>/<method>/seed<k>/            model.pt, history.json
    results/runs/<task>/<method>/seed<k>/           metrics.json, energy.json
    results/                                        tables, figures, manifest, stamps, logs
    paper/appendix.tex

Every other profile gets the same tree under `out/<profile>/` (params.yaml
`paths.profiles_root`), and a reproduction or any other run can be pointed at its own root,
so no command of one profile can touch another's files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sdmb.core.errors import UserError

# The files inside an artifact's folder: the modules that read and write a folder name them from here.
MODEL = "model.pt"  # a checkpoint's weights, config and normalisation
HISTORY = "history.json"  # its training record (and model.pt's sha256)
BEHAVIOUR_RECORD = "training.json"  # a behaviour folder's record of its learner and policies
DATASET_INFO = "dataset.json"  # a dataset folder's record of where its data came from


@dataclass(frozen=True)
class Paths:
    root: Path

    @classmethod
    def for_profile(cls, params: dict, profile_name: str, root: str | Path | None = None) -> "Paths":
        """The tree of `profile_name`: `root` when given, the repository root for the frozen profile, else out/<profile>."""
        if root not in (None, ""):
            return cls(Path(root))
        layout = params.get("paths") or {}
        for key in ("frozen_profile", "profiles_root"):
            if not isinstance(layout.get(key), str) or not layout[key]:
                raise UserError(f"params.yaml paths.{key} must be a non-empty string: restore it from the repository's params.yaml.")
        if profile_name == layout["frozen_profile"]:
            return cls(Path("."))
        return cls(Path(layout["profiles_root"]) / profile_name)

    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def behaviour(self) -> Path:
        return self.root / "data" / "behaviour"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def results(self) -> Path:
        return self.root / "results"

    @property
    def paper(self) -> Path:
        return self.root / "paper"

    @property
    def logs(self) -> Path:
        return self.results / "logs"

    def benchmark(self, job: str) -> Path:
        """A tree-wide job's Snakemake benchmark file (`behaviour-{domain}`, `dataset-{task}`); a run's are in its run_dir."""
        return self.logs / f"{job}.benchmark.tsv"

    @property
    def stamps(self) -> Path:
        """Settings stamps: rewritten only when a job's settings change, so their mtime drives reruns."""
        return self.results / "stamps"

    @property
    def runs(self) -> Path:
        return self.results / "runs"

    @property
    def figures(self) -> Path:
        return self.results / "figures"

    @property
    def studies(self) -> Path:
        """Study profiles' reports published into this tree (sdmb/reports/published.py)."""
        return self.results / "studies"

    def study_dir(self, profile: str) -> Path:
        return self.studies / profile

    def behaviour_dir(self, domain: str) -> Path:
        return self.behaviour / domain

    def dataset_dir(self, task: str) -> Path:
        return self.data / task

    def run_dir(self, task: str, method: str, seed: int | str) -> Path:
        return self.runs / task / method / f"seed{seed}"

    def checkpoint_dir(self, task: str, method: str, seed: int | str) -> Path:
        return self.checkpoints / task / method / f"seed{seed}"

    # The files Snakemake tracks, one function each, so the Snakefile and sdmb.pipeline.freshness agree.
    def behaviour_info(self, domain: str) -> Path:
        return self.behaviour_dir(domain) / BEHAVIOUR_RECORD

    def dataset_info(self, task: str) -> Path:
        return self.dataset_dir(task) / DATASET_INFO

    def model(self, task: str, method: str, seed: int | str) -> Path:
        return self.checkpoint_dir(task, method, seed) / MODEL

    def history(self, task: str, method: str, seed: int | str) -> Path:
        return self.checkpoint_dir(task, method, seed) / HISTORY

    def metrics(self, task: str, method: str, seed: int | str) -> Path:
        return self.run_dir(task, method, seed) / "metrics.json"

    def energy(self, task: str, method: str, seed: int | str) -> Path:
        return self.run_dir(task, method, seed) / "energy.json"

    @property
    def tables_md(self) -> Path:
        return self.results / "tables.md"

    @property
    def tables_csv(self) -> Path:
        return self.results / "tables.csv"

    @property
    def runs_csv(self) -> Path:
        return self.results / "runs.csv"

    @property
    def manifest(self) -> Path:
        return self.results / "manifest.json"

    @property
    def summary(self) -> Path:
        """The tables' headline numbers, which DVC's metrics read."""
        return self.results / "summary.json"

    @property
    def claims_md(self) -> Path:
        """The paper's claims with this tree's measurement and verdict (sdmb/reports/claims.py)."""
        return self.results / "claims.md"

    @property
    def claims_csv(self) -> Path:
        return self.results / "claims.csv"

    @property
    def method_metrics_dir(self) -> Path:
        """One file of headline numbers per method, DVC's metrics: `dvc metrics show` reads as a table of
        methods (rows) by task and protocol (columns)."""
        return self.results / "metrics"

    def method_metrics(self, method: str) -> Path:
        return self.method_metrics_dir / f"{method}.json"

    @property
    def record(self) -> Path:
        """What each output was made from (sdmb/pipeline/freshness.py), written after a successful run."""
        return self.results / "artifacts.json"

    @property
    def committed(self) -> bool:
        """The frozen profile's tree, the repository root: its small outputs are committed to git, while
        every other tree lies under a git-ignored folder and DVC caches all of its outputs."""
        return self.root == Path(".")

    @property
    def views(self) -> Path:
        """The tables' plot views, which DVC's plots read (sdmb/pipeline/dvc_plots.py)."""
        return self.results / "plots"

    def tables_outputs(self) -> list[Path]:
        """The files of `sdmb tables` that Snakemake tracks."""
        return [self.tables_md, self.tables_csv, self.runs_csv, self.manifest]

    def tables_written(self) -> list[Path]:
        """Everything `sdmb tables` writes, folders included: what DVC tracks."""
        return [self.tables_md, self.tables_csv, self.runs_csv, self.figures, self.manifest, self.views, self.summary,
                self.claims_md, self.claims_csv]

    def datasets_on_disk(self) -> list[str]:
        """The tasks with a dataset.json in this tree."""
        return sorted(info.parent.name for info in self.data.glob(f"*/{DATASET_INFO}"))

    def finished_runs(self) -> list[tuple[str, str, int]]:
        """(task, method, seed) of every run with a metrics.json in this tree, for a report without a plan."""
        found = []
        for path in sorted(self.runs.glob("*/*/seed*/metrics.json")):
            seed_dir = path.parent
            seed = seed_dir.name.removeprefix("seed")
            if seed.isdigit():
                found.append((seed_dir.parent.parent.name, seed_dir.parent.name, int(seed)))
        return found

    @property
    def availability(self) -> Path:
        """Which tasks' data could be had when the tables were last built (the `availability` job)."""
        return self.results / "availability.json"

    @property
    def appendix(self) -> Path:
        return self.paper / "appendix.tex"
