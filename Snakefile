# sdmb-bench pipeline: dataset -> train -> evaluate -> energy -> tables / appendix.
# Rules are thin: every job is one `sdmb` subcommand; the logic lives in the package.
#   snakemake --cores 2 results/tables.md            # the frozen default profile (mujoco), at the repository root
#   snakemake --cores 2 --config profile=smoke       # any other profile: its tables + appendix under out/<profile>/
#   snakemake --cores 2 --config profile=quick root=reproductions/quick   # a profile into a tree of your choice
#   snakemake --workflow-profile profiles/slurm --config profile=paper      # on a SLURM cluster (docs/CLUSTER.md)
# Paths come from sdmb/core/layout.py; sdmb/pipeline/freshness.py keeps Snakemake's view true to content (see its docstring).
import re
import shlex
import sys

from sdmb.core.errors import UserError
from sdmb.core.io import read_json
from sdmb.data.tasks import get_task
from sdmb.pipeline.config import load_params
from sdmb.pipeline.dvc_stages import commit_for_dvc
from sdmb.pipeline.freshness import record, settle
from sdmb.pipeline.jobs import Graph
from sdmb.pipeline.resources import ProfileResources
from sdmb.pipeline.stages import plan, resolve


try:  # sdmb's own loader first: it bounds nesting and aliases while reading, where Snakemake's would recurse or copy
    load_params("params.yaml")
except UserError as error:
    print(f"sdmb: error: {error}", file=sys.stderr)
    sys.exit(2)


configfile: "params.yaml"


ROOT = config.pop("root", None)  # a command-line choice, not a setting of params.yaml
try:
    PROFILE, PATHS = resolve(config, config.get("profile"), ROOT)  # refuses another profile's tree
    PLAN = plan(PROFILE, PATHS)
    GRAPH = Graph(config, PROFILE, PATHS, PLAN)  # every job's inputs, outputs and settings (sdmb/pipeline/jobs.py)
except UserError as error:  # one sentence, as from the sdmb command, not a traceback
    print(f"sdmb: error: {error}", file=sys.stderr)
    sys.exit(2)
# Every job's command is built from quoted words: a root, a path or a wildcard is data, never shell (issue 41).
SDMB = shlex.join(["sdmb", "--params", str(workflow.configfiles[0]), "--profile", PROFILE.name,
                   *(["--root", str(PATHS.root)] if ROOT else [])])
RUN = ("{task}", "{method}", "{seed}")
RES = ProfileResources(config, PROFILE, PLAN.generated_tasks)  # threads, mem_mb, runtime, gpu of every job

LOST = []  # outputs missing from their folders (a kill, a deletion): `all` asks for them, or Snakemake would skip them
if workflow.is_main_process:  # jobs on a cluster re-read this file: only the scheduler settles
    LOST = settle(GRAPH)["lost"]


onsuccess:  # what each output was made from, for the next parse; and for DVC, when dvc.yaml is this profile's
    record(GRAPH)
    commit_for_dvc(config, PROFILE, PATHS)


localrules: all, availability, download  # on the submit host: it has the network, compute nodes may not


wildcard_constraints:  # names hold regex characters (sdmb@beta=0.1, hopper-medium+obs0.1): escaped
    seed=r"\d+",
    task="|".join(map(re.escape, PLAN.dataset_tasks)),
    method="|".join(map(re.escape, PROFILE.methods)),


def _inputs(rule):
    """A rule's input function: the job's inputs and settings stamp, as the job graph declares them."""
    return lambda wildcards: GRAPH.inputs(rule, wildcards)


def _tables_inputs(wildcards):  # waits for the availability check: the runs of tasks whose data could be had
    return GRAPH.tables_inputs(read_json(checkpoints.availability.get().output[0])["unavailable"])


rule all:  # every run, so that a dry run shows them all before the availability check has run
    input:
        PATHS.results / "tables.md",
        PATHS.appendix,
        GRAPH.job("tables").inputs,
        LOST,


checkpoint availability:  # which tasks' data can be had now (network included): what the tables wait for
    output:
        PATHS.availability,
    params:  # a dataset fetched by hand makes the check run again
        present=[t for t in PLAN.download_tasks if PATHS.dataset_info(t).exists()],
    log:
        PATHS.logs / "availability.log",
    threads: 1
    resources:
        mem_mb=RES.check().mem_mb,
        runtime=RES.check().runtime_min,
    shell:
        "{SDMB} plan --output {output:q} 2> {log:q}"


rule tables:
    input:
        _tables_inputs,
    output:
        PATHS.tables_outputs(),
    log:
        PATHS.logs / "tables.log",
    threads: 1
    resources:
        mem_mb=RES.report().mem_mb,
        runtime=RES.report().runtime_min,
    shell:
        "{SDMB} tables 2> {log:q}"


rule appendix:
    input:
        _inputs("appendix"),
    output:
        PATHS.appendix,
    log:
        PATHS.logs / "appendix.log",
    threads: 1
    resources:
        mem_mb=RES.report().mem_mb,
        runtime=RES.report().runtime_min,
    shell:
        "{SDMB} appendix 2> {log:q}"


rule behaviour:
    input:
        _inputs("behaviour"),
    output:
        PATHS.behaviour_info("{domain}"),
    log:
        PATHS.logs / "behaviour-{domain}.log",
    benchmark:
        PATHS.benchmark("behaviour-{domain}")
    threads: 1
    resources:
        mem_mb=lambda w: RES.behaviour(w.domain).mem_mb,
        runtime=lambda w: RES.behaviour(w.domain).runtime_min,
    shell:
        "SDMB_THREADS={threads} {SDMB} behaviour {wildcards.domain:q} 2> {log:q}"


rule download:  # a published dataset: fails offline with the command that fetches it
    input:
        _inputs("download"),
    output:
        PATHS.dataset_info("{task}"),
    wildcard_constraints:
        task=GRAPH.wildcard_pattern("download", "task"),
    log:
        PATHS.logs / "dataset-{task}.log",
    threads: 1
    resources:
        mem_mb=lambda w: RES.dataset(w.task).mem_mb,
        runtime=lambda w: RES.dataset(w.task).runtime_min,
    shell:
        "{SDMB} dataset {wildcards.task:q} 2> {log:q}"


rule dataset:
    input:
        _inputs("dataset"),
    output:
        PATHS.dataset_info("{task}"),
    wildcard_constraints:
        task=GRAPH.wildcard_pattern("dataset", "task"),
    log:
        PATHS.logs / "dataset-{task}.log",
    benchmark:
        PATHS.benchmark("dataset-{task}")
    threads: 1
    resources:
        mem_mb=lambda w: RES.dataset(w.task).mem_mb,
        runtime=lambda w: RES.dataset(w.task).runtime_min,
    shell:
        "{SDMB} dataset {wildcards.task:q} 2> {log:q}"


rule noisy_dataset:  # a clean dataset with Gaussian noise, derived deterministically (sdmb/data/noise.py)
    input:
        _inputs("noisy_dataset"),
    output:
        PATHS.dataset_info("{task}"),
    wildcard_constraints:
        task=GRAPH.wildcard_pattern("noisy_dataset", "task"),
    log:
        PATHS.logs / "dataset-{task}.log",
    threads: 1
    resources:
        mem_mb=lambda w: RES.dataset(get_task(w.task).parent).mem_mb,
        runtime=lambda w: RES.dataset(get_task(w.task).parent).runtime_min,
    shell:
        "{SDMB} dataset {wildcards.task:q} 2> {log:q}"


rule train:
    input:
        _inputs("train"),
    output:
        model=PATHS.model(*RUN),
        history=PATHS.history(*RUN),
    log:
        PATHS.run_dir(*RUN) / "train.log",
    benchmark:
        PATHS.run_dir(*RUN) / "train.benchmark.tsv"
    threads: lambda w: RES.train(w.task, w.method).threads
    resources:
        mem_mb=lambda w: RES.train(w.task, w.method).mem_mb,
        runtime=lambda w: RES.train(w.task, w.method).runtime_min,
        gpu=lambda w: RES.train(w.task, w.method).gpu,
    shell:
        "SDMB_THREADS={threads} {SDMB} train {wildcards.task:q} {wildcards.method:q} {wildcards.seed:q} 2> {log:q}"


rule evaluate:
    input:
        _inputs("evaluate"),
    output:
        PATHS.metrics(*RUN),
    log:
        PATHS.run_dir(*RUN) / "evaluate.log",
    benchmark:
        PATHS.run_dir(*RUN) / "evaluate.benchmark.tsv"
    threads: 1
    resources:
        mem_mb=lambda w: RES.evaluate(w.task, w.method).mem_mb,
        runtime=lambda w: RES.evaluate(w.task, w.method).runtime_min,
    shell:
        "SDMB_THREADS={threads} {SDMB} evaluate {wildcards.task:q} {wildcards.method:q} {wildcards.seed:q} 2> {log:q}"


rule energy:
    input:
        _inputs("energy"),
    output:
        PATHS.energy(*RUN),
    log:
        PATHS.run_dir(*RUN) / "energy.log",
    benchmark:
        PATHS.run_dir(*RUN) / "energy.benchmark.tsv"
    threads: 1
    resources:  # rollouts, like the evaluation
        mem_mb=lambda w: RES.evaluate(w.task, w.method).mem_mb,
        runtime=lambda w: RES.evaluate(w.task, w.method).runtime_min,
    shell:
        "SDMB_THREADS={threads} {SDMB} energy {wildcards.task:q} {wildcards.method:q} {wildcards.seed:q} 2> {log:q}"
