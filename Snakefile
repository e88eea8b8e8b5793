# sdmb-bench pipeline: dataset -> train -> evaluate -> energy -> tables / appendix.
# Rules are thin: every job is one `sdmb` subcommand; the logic lives in the package.
#   snakemake --cores 2 results/tables.md                         # default profile (params.yaml)
#   snakemake --cores 2 --config profile=smoke results/tables.md  # another profile
from sdmb.config import generation_settings, get_profile, run_settings, settings_digest
from sdmb.pipeline import Paths, plan
from sdmb.tasks import get_task


configfile: "params.yaml"


PROFILE = get_profile(config, config.get("profile"))
PATHS = Paths.from_params(config)
PLAN = plan(PROFILE, PATHS)
SDMB = f"sdmb --params {workflow.configfiles[0]} --profile {PROFILE.name}"
RUNS = "results/runs/{task}/{method}/seed{seed}"
CKPT = "checkpoints/{task}/{method}/seed{seed}"


wildcard_constraints:
    seed=r"\d+",
    task="|".join(PROFILE.tasks),
    method="|".join(PROFILE.methods),


def _expand(pattern, runs):
    return [pattern.format(**run) for run in runs]


def _behaviour_input(wildcards):
    if wildcards.task in PLAN["generated_tasks"]:
        return f"{PATHS.behaviour}/{get_task(wildcards.task).domain}/training.json"
    return []


rule tables:
    input:
        _expand(RUNS + "/metrics.json", PLAN["runs"]),
        _expand(RUNS + "/energy.json", PLAN["energy_runs"]),
    output:
        "results/tables.md",
        "results/tables.csv",
    params:
        digest=settings_digest(PLAN),
    log:
        "results/logs/tables.log",
    shell:
        "{SDMB} tables 2> {log}"


rule appendix:
    input:
        "results/tables.md",
    output:
        "paper/appendix.tex",
    log:
        "results/logs/appendix.log",
    shell:
        "{SDMB} appendix 2> {log}"


rule behaviour:
    output:
        f"{PATHS.behaviour}/{{domain}}/training.json",
    params:
        digest=lambda w: settings_digest(generation_settings(config, PROFILE, w.domain)),
    log:
        "results/logs/behaviour-{domain}.log",
    benchmark:
        "results/benchmarks/behaviour-{domain}.tsv"
    threads: 1
    shell:
        "SDMB_THREADS={threads} {SDMB} behaviour {wildcards.domain} 2> {log}"


rule dataset:
    input:
        _behaviour_input,
    output:
        f"{PATHS.data}/{{task}}/dataset.json",
    log:
        "results/logs/dataset-{task}.log",
    benchmark:
        "results/benchmarks/dataset-{task}.tsv"
    shell:
        "{SDMB} dataset {wildcards.task} 2> {log}"


rule train:
    input:
        f"{PATHS.data}/{{task}}/dataset.json",
    output:
        model=CKPT + "/model.pt",
        history=CKPT + "/history.json",
    params:
        digest=lambda w: settings_digest(run_settings(config, PROFILE, w.method)),
    log:
        RUNS + "/train.log",
    benchmark:
        RUNS + "/train.benchmark.tsv"
    threads: 1
    shell:
        "SDMB_THREADS={threads} {SDMB} train {wildcards.task} {wildcards.method} {wildcards.seed} 2> {log}"


rule evaluate:
    input:
        CKPT + "/model.pt",
    output:
        RUNS + "/metrics.json",
    log:
        RUNS + "/evaluate.log",
    threads: 1
    shell:
        "SDMB_THREADS={threads} {SDMB} evaluate {wildcards.task} {wildcards.method} {wildcards.seed} 2> {log}"


rule energy:
    input:
        CKPT + "/model.pt",
        RUNS + "/metrics.json",
    output:
        RUNS + "/energy.json",
    log:
        RUNS + "/energy.log",
    threads: 1
    shell:
        "SDMB_THREADS={threads} {SDMB} energy {wildcards.task} {wildcards.method} {wildcards.seed} 2> {log}"
