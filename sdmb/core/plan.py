"""What a profile runs: the one plan type, made by `sdmb.pipeline.stages.plan` from the profile alone and
read by the job graph, the Snakefile, `sdmb plan` and the reports.

It lives on the floor because the reports (below the pipeline) read it as much as the pipeline does;
what a method's spec says about a run (whether it measures energy, the methods' order) is asked of
the registry by whoever needs it, so the plan itself stays plain data.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from sdmb.core.layout import Paths


@dataclass(frozen=True)
class PlannedRun:
    task: str
    method: str
    seed: int


@dataclass(frozen=True)
class Plan:
    """The runs of a profile and the datasets behind them; `unavailable`: tasks whose data cannot be had now."""

    runs: list[PlannedRun]
    energy_runs: frozenset[PlannedRun] | None = None  # None: every run of a method whose spec measures energy
    unavailable: dict[str, str] = field(default_factory=dict)  # task -> why (the availability job's finding)
    profile: str = ""
    dataset_tasks: list[str] = field(default_factory=list)  # the tasks, the clean parents of noisy ones, the noisy ones
    noisy_tasks: list[str] = field(default_factory=list)
    behaviour_domains: list[str] = field(default_factory=list)  # domains whose behaviour policy the profile trains
    generated_tasks: list[str] = field(default_factory=list)  # datasets rolled out from those policies
    download_tasks: list[str] = field(default_factory=list)  # datasets only a download can supply

    @classmethod
    def discover(cls, paths: Paths) -> Plan:
        """Every run found in the tree, for a report without a profile's plan."""
        return cls([PlannedRun(*run) for run in paths.finished_runs()])

    def with_unavailable(self, unavailable: dict[str, str]) -> Plan:
        return replace(self, unavailable=dict(unavailable))

    @property
    def tasks(self) -> list[str]:
        """The runs' tasks in plan order, then any unavailable task without a run."""
        return list(dict.fromkeys([*(r.task for r in self.runs), *self.unavailable]))

    @property
    def methods(self) -> list[str]:
        """The runs' methods in plan order."""
        return list(dict.fromkeys(r.method for r in self.runs))

    @property
    def seeds(self) -> list[int]:
        return sorted({r.seed for r in self.runs})

    def as_json(self) -> dict:
        """`sdmb plan`'s output."""
        runs = lambda runs: [asdict(r) for r in runs]  # noqa: E731
        return {"profile": self.profile, "tasks": self.tasks, "dataset_tasks": self.dataset_tasks,
                "noisy_tasks": self.noisy_tasks, "behaviour_domains": self.behaviour_domains,
                "generated_tasks": self.generated_tasks, "download_tasks": self.download_tasks,
                "runs": runs(self.runs), "energy_runs": runs(r for r in self.runs if r in (self.energy_runs or ())),
                "unavailable": self.unavailable}
