"""The job graph, declared once: every job's command, inputs, outputs and the params.yaml keys it reads.

The Snakefile's rules take their inputs from this table, `sdmb/pipeline/freshness.py` its DAG and its
settings stamps, and `sdmb/pipeline/dvc_stages.py` every stage of dvc.yaml, so the two engines cannot
disagree about what a job reads: a job's settings stamp holds the values of exactly the keys it
declares, as DVC's `params` for its stage do, and both rerun it when one of them changes.

Keys are dotted paths into params.yaml. A profile inherits its `base`'s keys (sdmb/pipeline/config.py
`resolve_profile`), so a key of a profile stands also for the same key of every profile it
inherits from; only keys present in params.yaml are declared (DVC refuses a missing one).
Structural keys (a profile's tasks, methods, seeds, sweeps) change the graph itself, not a job.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdmb.core.layout import Paths
from sdmb.core.plan import Plan
from sdmb.data.tasks import get_task
from sdmb.models.methods import method_sources
from sdmb.models.variants import parse as parse_variant
from sdmb.pipeline.config import Profile, growing_profiles, profile_bases

BOTH = ("snakemake", "dvc")
NEVER = "(?!)"  # a pattern that matches nothing: a rule without jobs in this profile
REPORTED_CSV = Path("paper/reported.csv")
# The code a job runs beyond the CLI: DVC reruns a stage when it changes (Snakemake does not track code).
TRAINING_SOURCES = ("sdmb/running/training.py", "sdmb/running/trajectories.py", "sdmb/running/evaluation.py", "sdmb/models/methods.py", "sdmb/data/datasets.py")


@dataclass(frozen=True)
class Job:
    rule: str  # the Snakemake rule; the DVC stage's kind
    wildcards: tuple[tuple[str, str], ...]  # the rule's wildcards for this job ((), or domain, task, task/method/seed)
    command: str  # the `sdmb` subcommand and its arguments
    inputs: tuple[Path, ...]  # files it reads that other jobs make
    outputs: tuple[Path, ...]  # the files Snakemake tracks
    tracked: tuple[Path, ...]  # what DVC tracks: the outputs, or the folders that hold them
    keys: tuple[str, ...]  # the params.yaml keys it reads
    sources: tuple[str, ...] = ()  # the package code (and data files of git) it runs on
    cached: bool = True  # DVC caches its outputs (False: small files committed to git)
    engines: tuple[str, ...] = BOTH

    @property
    def kind(self) -> str:
        """The DVC stage's kind: a download and a noisy dataset are datasets there."""
        return "dataset" if self.rule in ("download", "noisy_dataset") else self.rule

    @property
    def stamp(self) -> str | None:
        """Its settings stamp's name: the jobs that read the same keys share one (a method's trainings,
        a domain's datasets, every evaluation)."""
        if not self.keys:
            return None
        values = dict(self.wildcards)
        if self.kind == "dataset":
            return f"dataset-{get_task(values['task']).domain}"
        group = values.get("domain") or (values.get("method") if self.rule == "train" else None)
        return f"{self.rule}-{group}" if group else self.rule

    @property
    def name(self) -> str:
        """The job's DVC stage name: DVC reserves '@' (foreach), ':' and '/', so every character outside
        [A-Za-z0-9_-] of a variant or noisy task name ('@', '=', '.', '+') becomes '_'."""
        values = dict(self.wildcards)
        parts = [values[k] for k in ("domain", "task", "method") if k in values]
        parts += [f"seed{values['seed']}"] if "seed" in values else []
        return "-".join([self.kind, *(re.sub(r"[^A-Za-z0-9_-]", "_", "-".join(parts)),)] if parts else [self.kind])


class Graph:
    """A profile's jobs in topological order, looked up by rule and wildcards (the Snakefile's input functions)."""

    def __init__(self, params: dict, profile: Profile, paths: Paths, plan: Plan):
        self.params, self.profile, self.paths, self.plan = params, profile, paths, plan
        self.jobs = _jobs(params, profile, paths, plan)
        self._by_wildcards = {(j.rule, j.wildcards): j for j in self.jobs}

    def job(self, rule: str, **wildcards: Any) -> Job:
        return self._by_wildcards[(rule, tuple((k, str(v)) for k, v in wildcards.items()))]

    def inputs(self, rule: str, wildcards) -> list[Path]:
        """A Snakemake rule's input: the job's inputs and its settings stamp."""
        return list(self.inputs_with_stamps(self.job(rule, **dict(wildcards.items()))))

    def tables_inputs(self, unavailable) -> list[Path]:
        """The tables' inputs less the runs of tasks whose data could not be had: a failed download
        does not hold the tables back."""
        dropped = {output for job in self.jobs if job.rule in ("evaluate", "energy")
                   and dict(job.wildcards)["task"] in unavailable for output in job.outputs}
        return [i for i in self.inputs("tables", {}) if i not in dropped]

    def wildcard_pattern(self, rule: str, wildcard: str) -> str:
        """The values `wildcard` takes in the rule's jobs, as a regular expression (names hold '@', '+', '.')."""
        values = dict.fromkeys(dict(j.wildcards)[wildcard] for j in self.jobs if j.rule == rule)
        return "|".join(map(re.escape, values)) or NEVER

    def stamp_path(self, name: str) -> Path:
        return self.paths.stamps / f"{name}.json"

    def stamps(self) -> dict[str, dict]:
        """Stamp name -> {key: its value in params.yaml} of the keys its jobs read."""
        return {job.stamp: {key: lookup(self.params, key) for key in job.keys}
                for job in self.jobs if job.stamp and "snakemake" in job.engines}

    def inputs_with_stamps(self, job: Job) -> tuple[Path, ...]:
        return (*job.inputs, *((self.stamp_path(job.stamp),) if job.stamp else ()))


# ------------------------------------------------------------------------------------------ keys
def lookup(params: dict, key: str) -> Any:
    """The value at a dotted key; a name may hold dots itself (profile `noise-eval0.1`): the longest match wins."""
    node, rest = params, key
    while rest:
        if not isinstance(node, dict):
            raise KeyError(key)
        name = next((n for n in sorted(map(str, node), key=len, reverse=True)
                     if rest == n or rest.startswith(n + ".")), None)
        if name is None:
            raise KeyError(key)
        node, rest = node[name], rest[len(name) + 1:]
    return node


def present(params: dict, *keys: str) -> tuple[str, ...]:
    """The keys among `keys` that exist in params.yaml, each profile key with its inherited ones."""

    def exists(key: str) -> bool:
        try:
            lookup(params, key)
        except (KeyError, TypeError):
            return False
        return True

    def inherited(key: str) -> list[str]:
        names = sorted(params["profiles"], key=len, reverse=True)  # a name may hold dots: the longest match
        name = next((n for n in names if key == f"profiles.{n}" or key.startswith(f"profiles.{n}.")), None)
        if name is None:
            return [key]
        rest = key[len(f"profiles.{name}"):]
        return [key] + [f"profiles.{base}{rest}" for base in profile_bases(params["profiles"], name)]

    return tuple(dict.fromkeys(k for key in keys for k in inherited(key) if exists(k)))


def generation_keys(params: dict, profile: Profile, domain: str) -> tuple[str, ...]:
    """The keys `sdmb.pipeline.config.generation_settings` merges for one domain."""
    prof = f"profiles.{profile.name}"
    return present(params, "generation.defaults", f"generation.domains.{domain}",
                   f"{prof}.generation.defaults", f"{prof}.generation.domains.{domain}")


def training_keys(params: dict, profile: Profile, method: str) -> tuple[str, ...]:
    """The keys `sdmb.pipeline.config.training_settings` reads: the method's reference, the profile's train and
    overrides, and the evaluation settings of training's own evaluation points."""
    prof, base = f"profiles.{profile.name}", parse_variant(method).base
    overrides = [f"{prof}.overrides.{m}" for m in dict.fromkeys((base, method))]
    return present(params, "device", f"methods.{base}", f"{prof}.train", *overrides,
                   *(f"{prof}.evaluation.{k}" for k in ("seed", "obs_noise", "max_episode_steps")))


def _base(method: str) -> str:
    return parse_variant(method).base


def _variants(method: str) -> tuple[str, ...]:
    """A variant's training runs sdmb/models/variants.py on top of its base method's code."""
    return ("sdmb/models/variants.py",) if _base(method) != method else ()


# ------------------------------------------------------------------------------------------ jobs
def _jobs(params: dict, profile: Profile, paths: Paths, plan: Plan) -> list[Job]:
    prof = f"profiles.{profile.name}"
    jobs: list[Job] = []
    for domain in plan.behaviour_domains:
        info = paths.behaviour_info(domain)
        jobs.append(Job("behaviour", (("domain", domain),), f"behaviour {domain}", (), (info,), (info.parent,),
                        generation_keys(params, profile, domain), ("sdmb/data/behaviour.py",)))
    for task in plan.dataset_tasks:
        info, parent = paths.dataset_info(task), get_task(task).parent
        if parent is not None:  # derived from its parent's data alone (sdmb/data/noise.py)
            jobs.append(Job("noisy_dataset", (("task", task),), f"dataset {task}", (paths.dataset_info(parent),),
                            (info,), (info.parent,), (), ("sdmb/data/datasets.py", "sdmb/data/noise.py")))
            continue
        domain = get_task(task).domain
        generated = task in plan.generated_tasks
        jobs.append(Job(
            "download" if task in plan.download_tasks else "dataset", (("task", task),), f"dataset {task}",
            (paths.behaviour_info(domain),) if generated else (), (info,), (info.parent,),
            present(params, f"{prof}.dataset_sources") + generation_keys(params, profile, domain),
            ("sdmb/data/datasets.py", *(("sdmb/data/behaviour.py",) if generated else ()))))
    device, evaluation = present(params, "device"), present(params, f"{prof}.evaluation")
    for run in plan.runs:
        task, method, seed = key = (run.task, run.method, run.seed)
        wildcards = (("task", task), ("method", method), ("seed", str(seed)))
        model, history, metrics = paths.model(*key), paths.history(*key), paths.metrics(*key)
        jobs.append(Job("train", wildcards, f"train {task} {method} {seed}", (paths.dataset_info(task),),
                        (model, history), (model, history), training_keys(params, profile, method),
                        (*TRAINING_SOURCES, *method_sources(method), *_variants(method))))
        jobs.append(Job("evaluate", wildcards, f"evaluate {task} {method} {seed}", (model, history),
                        (metrics,), (metrics,), device + evaluation, (), cached=False))
        if run in plan.energy_runs:  # its rollouts start from the evaluation's seeds and keep its episode cap
            energy = paths.energy(*key)
            jobs.append(Job("energy", wildcards, f"energy {task} {method} {seed}", (model, metrics), (energy,),
                            (energy,), device + present(params, "energy", *(f"{prof}.evaluation.{k}" for k in
                                                                           ("seed", "max_episode_steps"))),
                            ("sdmb/running/energy.py",), cached=False))
    runs = [o for rule in ("evaluate", "energy") for j in jobs if j.rule == rule for o in j.outputs]
    jobs.append(Job("availability", (), f"plan --output {paths.availability}", (), (paths.availability,),
                    (paths.availability,), (), ("sdmb/pipeline/stages.py", "sdmb/core/plan.py"), cached=False))
    # the footnote naming the profiles that build this one's missing paper tasks reads their task lists
    growing = tuple(f"profiles.{child}.tasks" for child in growing_profiles(params, profile.name))
    jobs.append(Job("tables", (), "tables", (paths.availability, *runs), tuple(paths.tables_outputs()),
                    tuple(paths.tables_written()), present(params, f"{prof}.bootstrap_reps") + growing,
                    ("sdmb/reports", str(REPORTED_CSV)), cached=False))
    generated = sorted({get_task(t).domain for t in profile.tasks if get_task(t).generatable})
    listed = dict.fromkeys(k for d in generated for k in generation_keys(params, profile, d) if not k.startswith(prof))
    jobs.append(Job("appendix", (), "appendix", (paths.tables_md,), (paths.appendix,), (paths.appendix,),
                    # it lists the profile, every method's settings, the generation and the energy settings
                    device + present(params, "energy", *(f"methods.{m}" for m in dict.fromkeys(map(_base, profile.methods))), prof) + tuple(listed) + growing,
                    ("sdmb/reports",), cached=False))
    jobs.append(_record_job(jobs, paths))
    return jobs


def _record_job(jobs: list[Job], paths: Paths) -> Job:
    """`dvc repro`'s last stage: the settings stamps and the record of what each output was made from
    (sdmb/pipeline/freshness.py), which Snakemake writes after its own runs, so that a tree DVC made is up
    to date for Snakemake too. It reads every output and every key DVC's stages read."""
    made = [job for job in jobs if "dvc" in job.engines]
    return Job("record", (), "record", tuple(o for job in made for o in job.outputs), (paths.record,),
               (paths.stamps, paths.record), tuple(dict.fromkeys(k for job in made for k in job.keys)),
               ("sdmb/pipeline/freshness.py", "sdmb/pipeline/jobs.py"), cached=False, engines=("dvc",))


def stamp_text(content: dict) -> str:
    return json.dumps(content, indent=2, sort_keys=True) + "\n"
