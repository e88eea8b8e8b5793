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

No tree leaves its place (`profile_folder`, `tree_root`, `profiles_root`):

- a profile's name is one safe folder name, `PROFILE_NAME`: lower-case letters, digits, '.', '_'
  and '-', starting with a letter or digit, at most 64 characters (never '.', '..', a '/', an
  absolute path, a name longer than a file system allows, nor one a case-insensitive disk would
  merge with another);
- `paths.profiles_root` is a relative folder inside the repository (the working folder: sdmb and
  Snakemake run at its root), with no '..', not the repository itself, not inside .git or .dvc;
- a root of `--root`, `--into` or Snakemake's `root=` is a folder the user names: text without
  control characters or braces (Snakemake would read `{...}` as a wildcard), never a system folder
  (`/etc`, `/usr`, ... and everything in them; `/`, `/tmp`, `/home` themselves), never the home
  folder itself, never a folder that holds the repository, never inside its .git or .dvc (a folder
  inside the repository is fine wherever the repository lives). It is resolved as given (symbolic
  links followed), so a link cannot lead around the rule.
  Another profile's tree is refused by sdmb.pipeline.ownership.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from sdmb.core.errors import UserError

# The files inside an artifact's folder: the modules that read and write a folder name them from here.
MODEL = "model.pt"  # a checkpoint's weights, config and normalisation
HISTORY = "history.json"  # its training record (and model.pt's sha256)
BEHAVIOUR_RECORD = "training.json"  # a behaviour folder's record of its learner and policies
DATASET_INFO = "dataset.json"  # a dataset folder's record of where its data came from

PROFILE_NAME = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")  # one folder name, the same on every file system
REPOSITORY_OWN = (".git", ".dvc")  # the repository's own records, which no tree may enter
# The system's folders: no tree inside these (the first) nor at these (the second; a folder inside them is fine).
SYSTEM_TREES = ("/etc", "/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/boot", "/dev", "/proc", "/sys",
                "/System", "/Library", "/private/etc")
SYSTEM_FOLDERS = ("/", "/tmp", "/var", "/var/tmp", "/opt", "/srv", "/mnt", "/media", "/home", "/root", "/Users",
                  "/private", "/private/tmp", "/private/var")
ROOT_FIX = "name a folder of its own with --root, --into or Snakemake's root= (e.g. reproductions/<profile>)"


def profile_folder(name: object) -> str:
    """`name` where it is one safe folder name (`PROFILE_NAME`), else a UserError saying the rule."""
    if isinstance(name, str) and PROFILE_NAME.fullmatch(name):
        return name
    shown = repr(name if not isinstance(name, str) or len(name) <= 70 else name[:70] + "...")
    raise UserError(f"params.yaml profiles: {shown} is not a safe profile name, and a profile's name is the folder of "
                    f"its tree: use one of at most 64 lower-case letters, digits, '.', '_' and '-', starting with a "
                    f"letter or digit (the pattern {PROFILE_NAME.pattern}), and rename it.")


def _unfit(text: str) -> str | None:
    """Why a path's text cannot be a tree's folder, or None: control characters, Snakemake's wildcard braces, or a
    folder name longer than file systems allow (255 bytes)."""
    if any(ord(c) < 32 or ord(c) == 127 for c in text):
        return "holds a control character (a newline?)"
    if "{" in text or "}" in text:
        return "holds a brace, which Snakemake reads as a wildcard"
    if any(len(part.encode()) > 255 for part in PurePosixPath(text).parts):
        return "holds a folder name longer than 255 bytes"
    return None


def profiles_root(value: str) -> Path:
    """`paths.profiles_root` where it is a relative folder inside the repository, else a UserError."""
    parts = PurePosixPath(value).parts
    why = (_unfit(value) or ("is an absolute path" if PurePosixPath(value).is_absolute() else None)
           or ("climbs out with '..'" if ".." in parts else None)
           or ("is the repository itself" if all(part == "." for part in parts) else None)
           or (f"lies inside the repository's {parts[0]}" if parts[0] in REPOSITORY_OWN else None))
    if why:
        raise UserError(f"params.yaml paths.profiles_root {value!r} {why}: it must be a relative folder inside the "
                        "repository, such as the default out, so that every profile's tree stays in the clone.")
    return Path(value)


def tree_root(root: object) -> Path:
    """A root the user named (`--root`, `--into`, `root=`), where it may hold a tree, else a UserError (the rules
    in this module's docstring)."""
    if not isinstance(root, (str, Path)):
        raise UserError(f"the root {root!r} is not a folder's path (Snakemake reads root=123, root=true or root=[a] as "
                        "a number, a truth value or a list): write it as a path, e.g. root=./NAME.")
    shown = repr(str(root))
    why = _unfit(str(root))
    if why:
        raise UserError(f"the root {shown} {why}: {ROOT_FIX}.")
    try:
        where, repository, home = Path(root).resolve(), Path.cwd().resolve(), Path.home().resolve()
    except (OSError, RuntimeError):  # a loop of symbolic links
        raise UserError(f"the root {shown} cannot be resolved (a loop of symbolic links?): {ROOT_FIX}.") from None
    inside = lambda folders: next((f for f in folders if where.is_relative_to(Path(f).resolve())), None)  # noqa: E731
    if where.is_relative_to(repository):  # the repository may live anywhere, even under /usr: only its records are barred
        own = inside([repository / name for name in REPOSITORY_OWN])
        why = None if own is None else f"lies in the repository's own {Path(own).name}"
    elif (system := inside(SYSTEM_TREES)) is not None:
        why = f"lies in the system folder {system}"
    elif where in {Path(f).resolve() for f in SYSTEM_FOLDERS}:
        why = f"is the system folder {where}"
    elif where == home:
        why = "is your home folder itself"
    elif repository.is_relative_to(where):
        why = f"holds the repository ({repository})"
    if why:
        raise UserError(f"the root {shown} {why}, where a profile's data/, checkpoints/ and results/ do not belong: "
                        f"{ROOT_FIX}.")
    return Path(root)


@dataclass(frozen=True)
class Paths:
    root: Path

    @classmethod
    def for_profile(cls, params: dict, profile_name: str, root: str | Path | None = None) -> "Paths":
        """The tree of `profile_name`: `root` when given, the repository root for the frozen profile, else out/<profile>;
        each checked against the rules of this module's docstring."""
        profile_folder(profile_name)
        if root not in (None, ""):
            return cls(tree_root(root))
        layout = params.get("paths") or {}
        for key in ("frozen_profile", "profiles_root"):
            if not isinstance(layout.get(key), str) or not layout[key]:
                raise UserError(f"params.yaml paths.{key} must be a non-empty string: restore it from the repository's params.yaml.")
        if profile_name == layout["frozen_profile"]:
            return cls(Path("."))
        return cls(profiles_root(layout["profiles_root"]) / profile_name)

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
