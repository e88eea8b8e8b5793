"""The job graph's declaration against what each job's command really reads.

For every profile kind of params.yaml, every setting (leaf) is changed one at a time: a job whose
resolved settings (the values its `sdmb` subcommand computes from params.yaml, through the same
functions it calls) change must declare a key above that leaf, so its Snakemake stamp and its DVC
params both see the change; a job that declares no such key must read nothing that changed.
tests/test_pipeline.py checks the same edits with the real engines.
"""

import copy
from pathlib import Path

import pytest

from sdmb.core.layout import Paths
from sdmb.data.tasks import get_task
from sdmb.pipeline.config import Profile, generation_settings, get_profile, load_params, resolve_profile, run_settings, training_settings
from sdmb.pipeline.dvc_stages import dvc_stages
from sdmb.pipeline.jobs import Graph
from sdmb.pipeline.stages import plan

REPO = Path(__file__).resolve().parents[1]
PARAMS = load_params(REPO / "params.yaml")
# One profile of each shape: the CI one, the frozen one, inherited evaluation noise, sweeps of variants.
PROFILES = ("smoke", "quick", "noise-eval0.2", "sensitivity")
STRUCTURAL = ("tasks", "methods", "seeds", "sweeps", "base")  # change the graph itself, not a job's settings


def _reads(params: dict, profile, job) -> object:
    """What the job's command computes from params.yaml (sdmb/pipeline/stages.py's stages)."""
    values = dict(job.wildcards)
    if job.rule == "behaviour":
        return generation_settings(params, profile, values["domain"])
    if job.rule in ("dataset", "download"):
        return generation_settings(params, profile, get_task(values["task"]).domain), profile.dataset_sources
    if job.rule == "train":
        settings = run_settings(params, profile, values["method"])
        return training_settings(params, profile, values["method"]), settings["evaluation"]["seed"]
    if job.rule == "evaluate":
        return run_settings(params, profile, values["method"])["evaluation"], params.get("device")
    if job.rule == "energy":
        evaluation = run_settings(params, profile, values["method"])["evaluation"]
        return params.get("energy"), evaluation["seed"], evaluation.get("max_episode_steps"), params.get("device")
    if job.rule == "tables":
        return profile.raw.get("bootstrap_reps")
    return None  # noisy datasets read their parent's data alone; the appendix is checked by its own test


def _leaves(node, parts=()):
    """(path as a tuple of names, value) of every setting; names may hold dots (profile `noise-eval0.1`)."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _leaves(value, (*parts, str(key)))
    elif not isinstance(node, list):
        yield parts, node


def _changed(value):
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value + 1
    return None if value is None else f"{value}-changed"


def _set(params: dict, key: tuple[str, ...], value) -> dict:
    edited = copy.deepcopy(params)
    node = edited
    *parents, last = key
    for part in parents:
        node = node[part]
    node[last] = value
    return edited


def _jobs_by_kind(graph: Graph) -> list:
    """One job per rule and per what its settings depend on (its method or domain), not per seed."""
    seen, jobs = set(), []
    for job in graph.jobs:
        values = dict(job.wildcards)
        group = (job.rule, values.get("method"), values.get("domain"), values.get("task") if job.rule != "train" else None)
        if group not in seen:
            seen.add(group)
            jobs.append(job)
    return jobs


@pytest.mark.parametrize("name", PROFILES)
def test_every_setting_a_job_reads_is_one_of_its_declared_keys(name):
    profile = get_profile(PARAMS, name)
    paths = Paths.for_profile(PARAMS, name)
    graph = Graph(PARAMS, profile, paths, plan(profile, paths))
    jobs = _jobs_by_kind(graph)
    before = {job: _reads(PARAMS, profile, job) for job in jobs}
    missed, checked = [], 0
    for parts, value in _leaves(PARAMS):
        if parts[-1] in STRUCTURAL or parts[0] in ("paths", "profile"):
            continue
        edited, leaf = _set(PARAMS, parts, _changed(value)), ".".join(parts)
        edited_profile = _unvalidated_profile(edited, profile)
        for job in jobs:
            try:
                after = _reads(edited, edited_profile, job)
            except Exception:  # noqa: BLE001 - a value the settings functions cannot merge: not a read we can compare
                continue
            checked += 1
            declared = any(leaf == key or leaf.startswith(key + ".") for key in job.keys)
            if after != before[job] and not declared:
                missed.append(f"{job.name} reads {leaf}")
    assert checked and not missed, missed


def _unvalidated_profile(params: dict, profile):
    """The profile as params.yaml now resolves it, without validation (an edited value may be out of range)."""
    raw = resolve_profile(params["profiles"], profile.name)
    return Profile(profile.name, profile.tasks, profile.methods, profile.seeds,
                   tuple(raw.get("dataset_sources", profile.dataset_sources)), raw)


@pytest.mark.parametrize("name", [p for p in PROFILES if "." not in p])
def test_dvc_params_and_snakemake_stamps_are_the_same_keys(name):
    profile = get_profile(PARAMS, name)
    paths = Paths.for_profile(PARAMS, name)
    graph = Graph(PARAMS, profile, paths, plan(profile, paths))
    stages = dvc_stages(PARAMS, profile, paths)["stages"]
    stamps = graph.stamps()
    for job in graph.jobs:
        if "dvc" not in job.engines:
            continue
        assert stages[job.name].get("params", []) == list(job.keys)
        if "snakemake" in job.engines:
            assert not job.keys or set(stamps[job.stamp]) == set(job.keys), job.name
        else:  # DVC's last stage, which writes every stamp, reads every key of them
            assert set(job.keys) == {k for stamp in stamps.values() for k in stamp}, job.name


def test_the_evaluation_seed_is_read_by_training_and_energy_but_no_other_profiles_key():
    """The drift the declaration ended: training's own evaluation points and the energy rollouts start
    from the evaluation seed, and no job of one profile reads another profile's settings."""
    profile = get_profile(PARAMS, "quick")
    paths = Paths.for_profile(PARAMS, "quick")
    edited = _set(PARAMS, ("profiles", "quick", "evaluation"), {"episodes": 50, "seed": 3})
    before = Graph(PARAMS, profile, paths, plan(profile, paths)).stamps()
    after = Graph(edited, profile, paths, plan(profile, paths)).stamps()
    assert {name for name in after if after[name] != before[name]} == {
        "train-bc", "train-dt", "train-pssa", "train-sdmb", "train-sdmb-noentropy", "evaluate", "energy", "appendix"}
    other = _set(PARAMS, ("profiles", "smoke", "train", "steps"), 7)
    assert Graph(other, profile, paths, plan(profile, paths)).stamps() == before


def test_a_profile_dvc_cannot_address_is_refused_in_one_sentence():
    """DVC splits param keys on '.': the settings of `noise-eval0.2` would be missing to it, never tracked."""
    from sdmb.core.errors import UserError

    profile = get_profile(PARAMS, "noise-eval0.2")
    with pytest.raises(UserError, match="DVC cannot address the settings of profile 'noise-eval0.2'"):
        dvc_stages(PARAMS, profile, Paths.for_profile(PARAMS, profile.name))


def test_restamp_and_rerecord_rewrite_a_trees_record_in_place(tmp_path):
    """tools/restamp's two uses, on a smoke tree whose record holds one output (the appendix) and whose
    other outputs never arrived: both keep what they cannot see and write the record where Paths says."""
    from sdmb.core.io import read_json, write_json
    from sdmb.pipeline.freshness import rerecord, restamp, write_stamps

    profile = get_profile(PARAMS, "smoke")
    paths = Paths(tmp_path)
    graph = Graph(PARAMS, profile, paths, plan(profile, paths))
    paths.appendix.parent.mkdir(parents=True)
    paths.appendix.write_text("appendix\n")
    write_stamps(graph)
    write_json(paths.record, {"profile": "smoke", "outputs": {}})
    assert restamp(graph) == {"kept": 0, "dropped": []}
    assert rerecord(graph, {"appendix"}) == [str(paths.appendix)]
    entry = read_json(paths.record)["outputs"][str(paths.appendix)]
    assert read_json(paths.record)["profile"] == "smoke" and entry["size"] == len("appendix\n")
