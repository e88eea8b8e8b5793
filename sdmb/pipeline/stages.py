"""The pipeline's stages as functions: files in, files out. The CLI and tests call these.

dataset -> train -> evaluate -> energy -> tables / appendix; each stage reads the files the
previous one wrote, so any stage can be rerun, cached, pushed and pulled on its own.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from sdmb.core.cpu import this_cpu
from sdmb.core.errors import UserError
from sdmb.core.io import read_json, write_json
from sdmb.core.layout import Paths, profile_folder
from sdmb.core.plan import Plan, PlannedRun
from sdmb.core.schema import Energy
from sdmb.core.validation import validate
from sdmb.data.tasks import get_task
from sdmb.models.methods import Dims, build_config, get_method
from sdmb.models.variants import parse as parse_variant
from sdmb.pipeline.config import (Profile, generation_settings, get_profile, growing_profiles, run_settings,
                                  training_settings)
from sdmb.pipeline.identity import check_behaviour, check_checkpoint, check_dataset, checkpoint_meta
from sdmb.pipeline.ownership import check_owner
from sdmb.pipeline.resources import evaluate_resources, train_resources

if TYPE_CHECKING:  # the reports import matplotlib: only the report stages load them
    from sdmb.reports import ReportSettings


# --------------------------------------------------------------------------------------- dataset
def stage_behaviour(params: dict, profile: Profile, domain: str, paths: Paths) -> dict:
    from sdmb.data.behaviour import GenerationConfig, train_behaviour

    config = validate(GenerationConfig, generation_settings(params, profile, domain), f"generation for '{domain}'")
    check_behaviour(paths.behaviour_dir(domain), domain, _behaviour_command(profile, domain))
    return train_behaviour(domain, paths.behaviour, config)


def _behaviour_command(profile: Profile, domain: str) -> str:
    return f"sdmb --profile {profile.name} behaviour {domain}"


def _dataset_command(profile: Profile, task: str) -> str:
    return f"sdmb --profile {profile.name} dataset {task}"


def stage_dataset(params: dict, profile: Profile, task_name: str, paths: Paths) -> dict:
    from sdmb.data.behaviour import GenerationConfig
    from sdmb.data.sources import prepare_dataset

    task = get_task(task_name)
    if task.parent is not None:  # a noisy task: derived from its parent's dataset (sdmb/data/noise.py)
        from sdmb.data.noise import derive_dataset

        info = derive_dataset(task, get_task(task.parent), paths.data)
    else:
        config = validate(GenerationConfig, generation_settings(params, profile, task.domain),
                                f"generation for '{task.domain}'")
        if task.generatable:
            check_behaviour(paths.behaviour_dir(task.domain), task.domain, _behaviour_command(profile, task.domain))
        info = prepare_dataset(task, paths.dataset_dir(task.name), list(profile.dataset_sources), config, paths.behaviour)
    check_dataset(paths.dataset_dir(task.name), info, task.name, _dataset_command(profile, task.name))
    return info


# ----------------------------------------------------------------------------------------- train
def _train_command(profile: Profile, task: str, method: str, seed: int) -> str:
    return f"sdmb --profile {profile.name} train {task} {method} {seed}"


def _eval_seed(profile: Profile, seed: int) -> int:
    return profile.settings.evaluation.seed + 1000 * seed  # distinct starts per training seed


def _run_name(task: str, method: str, seed: int) -> str:
    """How a non-finite rollout names the run (sdmb/running/evaluation.py)."""
    return f"run {task}/{method}/seed{seed}"


def _load_run(params: dict, profile: Profile, task: str, method: str, seed: int, paths: Paths, device):
    """The run's checkpoint, once it is intact (its recorded hash) and the one this job asks for (sdmb/pipeline/identity.py)."""
    from sdmb.running.checkpoints import load_run_checkpoint

    ckpt_dir, remake = paths.checkpoint_dir(task, method, seed), _train_command(profile, task, method, seed)
    model, normalization, payload = load_run_checkpoint(ckpt_dir, device, remake)
    check_checkpoint(paths.model(task, method, seed), payload, method, task, seed, training_settings(params, profile, method), remake)
    return model, normalization, payload


def stage_train(params: dict, profile: Profile, task_name: str, method: str, seed: int, paths: Paths) -> Path:
    from sdmb.running.checkpoints import save_checkpoint, write_history
    from sdmb.data.datasets import load_dataset
    from sdmb.running.evaluation import EvalSettings, rollout
    from sdmb.running.runtime import pick_device, seed_everything, set_threads
    from sdmb.running.training import TrainConfig, train
    from sdmb.running.trajectories import TrajectorySampler, compute_normalization

    task, spec = get_task(task_name), get_method(method)
    settings = run_settings(params, profile, method)
    set_threads(train_resources(method, settings, task.name).threads)
    generator = seed_everything(seed)
    device = pick_device(settings["device"])
    model_config = build_config(spec, settings["model"])  # a bad setting fails before any data is read
    train_config = validate(TrainConfig, settings["train"], f"methods.{method}.train")
    remake = _dataset_command(profile, task.name)
    data = load_dataset(task, paths.dataset_dir(task.name), remake=remake)
    check_dataset(paths.dataset_dir(task.name), data.info, task.name, remake)
    first = data.trajectories[0]
    dims = Dims(first["observations"].shape[1], first["actions"].shape[1], task.max_episode_steps)
    model = spec.build(model_config, dims).to(device)
    normalization = compute_normalization(data.trajectories, data.action_low, data.action_high)
    sampler = TrajectorySampler(
        data.trajectories, normalization, model.context_length, task.return_scale, task.max_episode_steps, device
    )
    targets = list(task.targets) if model.uses_returns else [None]
    reference = tuple(data.info["reference"])
    evaluation = profile.settings.evaluation
    eval_settings = EvalSettings(train_config.eval_episodes, _eval_seed(profile, seed), obs_noise=evaluation.obs_noise,
                                 max_episode_steps=evaluation.max_episode_steps)

    def evaluate(step: int) -> list[dict]:
        rates: dict | None = {} if spec.spiking else None
        results = rollout(model, task, normalization, targets, eval_settings, reference, device, firing_rates=rates,
                          run=_run_name(task.name, method, seed))
        return [{**result, "firing_rates": rates} for result in results]  # rates over all targets' episodes

    out_dir = paths.checkpoint_dir(task.name, method, seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    history = train(model, sampler, train_config, evaluate, out_dir, generator,
                    fingerprint={"settings": settings, "dataset": data.info["sha256"]})
    meta = {"task": task.name, "seed": seed, "profile": profile.name, "settings": settings, "dataset": data.info,
            "device": str(device), **checkpoint_meta(training_settings(params, profile, method))}
    digest = save_checkpoint(paths.model(task.name, method, seed), method, model, model_config, dims, normalization, meta)
    write_history(out_dir, history, digest)
    (out_dir / "state.pt").unlink(missing_ok=True)  # last: until history.json exists, a rerun resumes from it
    return paths.model(task.name, method, seed)


# -------------------------------------------------------------------------------------- evaluate
def stage_evaluate(params: dict, profile: Profile, task_name: str, method: str, seed: int, paths: Paths) -> Path:
    from sdmb.running.evaluation import EvalSettings, rollout
    from sdmb.running.runtime import pick_device, seed_everything, set_threads, versions
    from sdmb.models.spiking import neuron_parameters

    seed_everything(seed)
    task = get_task(task_name)
    settings = run_settings(params, profile, method)
    set_threads(evaluate_resources(method, settings, task.name).threads)
    device = pick_device(settings["device"])
    model, normalization, payload = _load_run(params, profile, task.name, method, seed, paths, device)
    history = read_json(paths.history(task.name, method, seed))
    dataset = payload["meta"]["dataset"]
    targets = list(task.targets) if model.uses_returns else [None]
    evaluation = profile.settings.evaluation
    episodes = evaluation.episodes
    firing_rates: dict | None = {} if get_method(method).spiking else None
    started = time.perf_counter()
    final = rollout(model, task, normalization, targets,
                    EvalSettings(episodes, _eval_seed(profile, seed), obs_noise=evaluation.obs_noise,
                                 max_episode_steps=evaluation.max_episode_steps),
                    tuple(dataset["reference"]), device, firing_rates=firing_rates, run=_run_name(task.name, method, seed))
    eval_time = time.perf_counter() - started
    steps = history["steps"]
    evaluations = history["evaluations"] + [{"step": steps, **result, "firing_rates": firing_rates} for result in final]
    summary = lambda e: {k: e[k] for k in ("step", "target", "normalized_mean", "return_mean")}  # noqa: E731
    metrics = {
        "task": task.name, "method": method, "seed": seed, "profile": profile.name,
        "dataset": {**{k: dataset.get(k) for k in ("ids", "source", "sha256", "reference", "reference_source", "episodes",
                                                   "steps", "returns", "lengths", "action_bound_fraction", "d4rl")},
                    **{k: dataset[k] for k in ("expert_level",) if k in dataset}},  # only where the data have an expert half
        "protocol": {
            "eval_episodes": episodes, "train_eval_episodes": history["config"]["eval_episodes"],
            "obs_noise": evaluation.obs_noise,
            "targets": targets, "return_scale": task.return_scale,
            **({"max_episode_steps": evaluation.max_episode_steps} if evaluation.max_episode_steps else {}),  # only where capped
            "last": "final evaluation, primary (first) target",
            "best": "max over evaluation points and targets (DSFormer's published protocol)",
        },
        "evaluations": evaluations,
        "last": summary({"step": steps, **final[0]}),
        "best": summary(max(evaluations, key=lambda e: e["normalized_mean"])),
        "firing_rates": firing_rates,
        **({"neuron_parameters": trained} if (trained := neuron_parameters(model)) else {}),  # Algorithm 1's (train_neurons)
        "train": {"steps": steps, "wall_time_s": history["wall_time_s"], "bf16": history.get("bf16", False),
                  "log": history["log"]},
        "evaluate": {"wall_time_s": eval_time},
        "config": payload["meta"]["settings"],
        "versions": versions(),
        "device": str(device),
        "cpu": this_cpu(),  # the float32 and bf16 kernels' code path follows the CPU kind (sdmb/core/cpu.py)
    }
    out = paths.metrics(task.name, method, seed)
    write_json(out, metrics)
    return out


def resolve(params: dict, profile_name: str | None, root: str | Path | None = None) -> tuple[Profile, Paths]:
    """The profile and its tree, refused where the tree belongs to another profile (sdmb.pipeline.ownership), where
    any profile's name is not one safe folder name, or where the tree would leave its place (sdmb.core.layout)."""
    if profile_name is not None and not isinstance(profile_name, str):  # Snakemake reads profile=1 as a number
        raise UserError(f"the profile {profile_name!r} is not a profile's name: pass one of {', '.join(params['profiles'])}.")
    profile = get_profile(params, profile_name)
    for name in params["profiles"]:  # every one: the others' trees are computed to keep out of them
        profile_folder(name)
    paths = Paths.for_profile(params, profile.name, root)
    check_owner(params, profile.name, paths)
    return profile, paths


# ------------------------------------------------------------------------------------------ plan
def dataset_unavailable_reason(task_name: str, profile: Profile, paths: Paths) -> str | None:
    """Why a task's dataset cannot be had under this profile's sources, or None if it can."""
    from sdmb.data import d4rl
    from sdmb.data.sources import minari_reachable

    task = get_task(task_name)
    if task.parent is not None:  # a noisy task can be had exactly when its parent can
        return dataset_unavailable_reason(task.parent, profile, paths)
    sources = profile.dataset_sources
    if "local" in sources and paths.dataset_info(task.name).exists():
        return None
    if "generate" in sources and task.generatable:
        return None
    if "standin" in sources and task.suite == "adroit":
        return None
    if "d4rl" in sources and (d4rl.dataset_dir() / d4rl.file_name(task)).is_file():
        return None
    if _downloads(task.name, profile) and minari_reachable():
        return None
    if task.minari_ids:
        ids = " ".join(task.minari_ids)
        return (f"needs the published Minari dataset(s) {ids} and no network is reachable: online, run "
                f"`pip install 'minari[hf]' && MINARI_DATASETS_PATH={paths.dataset_dir(task.name)} minari download {ids}` "
                f"or `sdmb dataset {task.name}`.")
    return f"cannot be generated locally and has no published dataset under sources {list(sources)}."


def unavailable_tasks(profile: Profile, paths: Paths) -> dict[str, str]:
    """The profile's tasks whose dataset cannot be had right now (network included), each with why and how to fetch it."""
    return {t: r for t in profile.tasks if (r := dataset_unavailable_reason(t, profile, paths))}


def plan(profile: Profile, paths: Paths) -> Plan:
    """What a profile runs: every task, run and behaviour domain, decided from the profile alone.

    Neither the network nor the disk changes the DAG: a task whose data only a download can
    supply ("download_tasks") is planned like any other, its download is its own job, and a
    download that fails offline stops only that task's runs. Which tasks can be had at run time
    is `unavailable_tasks`, checked by the `availability` job that the tables wait on.
    """
    noisy = [t for t in profile.tasks if get_task(t).parent is not None]
    parents = [get_task(t).parent for t in noisy]
    dataset_tasks = list(dict.fromkeys([*(t for t in profile.tasks if t not in noisy), *parents, *noisy]))
    generated = [t for t in dataset_tasks if _will_generate(t, profile, paths)]
    runs = [PlannedRun(t, m, s) for t in profile.tasks for m in profile.methods for s in profile.seeds]
    return Plan(runs, frozenset(r for r in runs if r.method in profile.energy_methods), profile=profile.name,
                dataset_tasks=dataset_tasks, noisy_tasks=noisy,
                behaviour_domains=sorted({get_task(t).domain for t in generated}), generated_tasks=generated,
                download_tasks=[t for t in dataset_tasks if t not in generated and _downloads(t, profile)])


def _downloads(task_name: str, profile: Profile) -> bool:
    """Whether the task's data come from a Minari download (the profile lists Minari, or d4rl where Minari holds D4RL's)."""
    from sdmb.data.d4rl import in_minari

    task, sources = get_task(task_name), profile.dataset_sources
    return ("minari" in sources and bool(task.minari_ids)) or ("d4rl" in sources and in_minari(task))


def _will_generate(task_name: str, profile: Profile, paths: Paths) -> bool:
    """Whether the task's data comes from a behaviour policy when no local copy exists.

    Decided from the profile alone, never from what is on disk or online, so the DAG does not
    change once a dataset has been made (that would make a second run redo everything).
    """
    from sdmb.data.d4rl import publishes

    task = get_task(task_name)
    sources = list(profile.dataset_sources)
    if "generate" not in sources or not task.generatable:
        return False
    earlier = sources[: sources.index("generate")]
    # d4rl first: D4RL's data are expected; without them the dataset job generates in place (sdmb/data/d4rl.py).
    return not (("minari" in earlier and task.minari_ids) or ("standin" in earlier and task.suite == "adroit")
                or ("d4rl" in earlier and publishes(task)))


# ---------------------------------------------------------------------------------------- energy
def stage_energy(params: dict, profile: Profile, task_name: str, method: str, seed: int, paths: Paths) -> Path:
    """Energy per inference from the trained checkpoint, on contexts recorded from evaluation rollouts."""
    from sdmb.running.energy import collect_contexts, measure_energy
    from sdmb.running.runtime import pick_device, seed_everything, set_threads

    seed_everything(seed)
    task = get_task(task_name)
    settings = run_settings(params, profile, method)
    set_threads(evaluate_resources(method, settings, task.name).threads)  # rollouts, like the evaluation's
    energy = validate(Energy, params.get("energy"), "energy")
    device = pick_device(settings["device"])
    model, normalization, payload = _load_run(params, profile, task.name, method, seed, paths, device)
    target = task.targets[0] if model.uses_returns else None
    contexts = collect_contexts(
        model, task, normalization, target,
        episodes=energy.episodes, seed=_eval_seed(profile, seed),
        reference=tuple(payload["meta"]["dataset"]["reference"]), device=device,
        max_steps=energy.max_steps, max_episode_steps=profile.settings.evaluation.max_episode_steps,
        run=_run_name(task.name, method, seed),
    )
    result = measure_energy(model, contexts, e_mac_pj=energy.e_mac_pj, e_ac_pj=energy.e_ac_pj)
    out = paths.energy(task.name, method, seed)
    write_json(out, {"task": task.name, "method": method, "seed": seed, "profile": profile.name,
                     "firing_rates_source": "evaluation rollouts of this checkpoint", **result})
    return out


# --------------------------------------------------------------------------------------- reports
REPORTED_CSV = Path("paper/reported.csv")


def _report_plan(profile: Profile, paths: Paths) -> Plan:
    """The plan every report takes: the pipeline's, with the tasks whose data cannot be had right now."""
    return plan(profile, paths).with_unavailable(unavailable_tasks(profile, paths))


def _base_methods_only(full: Plan) -> Plan:
    """The plan the main tables and the appendix report: variants (sdmb@beta=0.1) have their own study report."""
    keep = lambda runs: [r for r in runs if not parse_variant(r.method).is_variant]  # noqa: E731
    return replace(full, runs=keep(full.runs), energy_runs=frozenset(keep(full.energy_runs)))


def report_settings(params: dict, profile: Profile) -> ReportSettings:
    """How the tables and the appendix of `profile` are made, the same for both."""
    from sdmb.reports import ReportSettings

    growing = {task: (child, Paths.for_profile(params, child).tables_md.as_posix())
               for child, tasks in growing_profiles(params, profile.name).items() for task in tasks}
    return ReportSettings(profile.name, profile.raw, REPORTED_CSV, bootstrap_reps=profile.settings.bootstrap_reps,
                          growing=growing)


def stage_tables(params: dict, profile: Profile, paths: Paths):
    from sdmb.reports import build_tables
    from sdmb.reports.published import committed_studies
    from sdmb.reports.studies import write_studies

    full = _report_plan(profile, paths)
    base = params["profiles"][profile.name].get("base")
    studies = write_studies(paths, full, base and Paths.for_profile(params, base))  # before tables.md links them
    studies += committed_studies(paths)  # study profiles' reports published into this tree (publish-study)
    return build_tables(paths, _base_methods_only(full), report_settings(params, profile), studies)


def _recorded_settings(paths: Paths, profile: Profile, method: str) -> dict | None:
    """The settings a method's runs were made with (metrics.json `config`): what the appendix must list,
    even when params.yaml has moved on since."""
    for task in profile.tasks:
        for seed in profile.seeds:
            metrics = paths.metrics(task, method, seed)
            if metrics.exists():
                return read_json(metrics).get("config")
    return None


def stage_appendix(params: dict, profile: Profile, paths: Paths):
    from sdmb.reports import build_appendix

    methods = {m: _recorded_settings(paths, profile, m) or run_settings(params, profile, m) for m in profile.methods}
    evaluation = next((s["evaluation"] for s in methods.values() if "evaluation" in s), None)
    used = {
        "profile": {**profile.raw, **({"evaluation": evaluation} if evaluation else {})},
        "methods": methods,
        "generation": {d: generation_settings(params, profile, d)
                       for d in sorted({get_task(t).domain for t in profile.tasks if get_task(t).generatable})},
        "energy": params.get("energy", {}),
    }
    return build_appendix(paths, _base_methods_only(_report_plan(profile, paths)), report_settings(params, profile), used)


def stage_record(params: dict, profile: Profile, paths: Paths) -> dict:
    """`dvc repro`'s last stage: the stamps and the record Snakemake writes after its runs (jobs.py `_record_job`)."""
    from sdmb.pipeline.freshness import record, write_stamps
    from sdmb.pipeline.jobs import Graph

    graph = Graph(params, profile, paths, plan(profile, paths))
    write_stamps(graph)
    return record(graph, vouched=True)
