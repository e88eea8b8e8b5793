"""Methods from other packages: the example plugin through every stage, and the errors of bad plugins.

A plugin is found through its entry point (group `sdmb.methods`), so these tests install it the
way pip records it, without pip: a `<name>-<version>.dist-info` folder with METADATA and
entry_points.txt in a temporary folder on PYTHONPATH, next to the package's source folder. The
entry point is read from the example's own pyproject.toml, so a wrong line there fails here.
If the example is also pip-installed (`pip install -e examples/sdmb-plugin-example`), Python
sees one distribution of that name, not a clash.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from sdmb.models.methods import ENTRY_POINT_GROUP

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: tomlkit reads TOML too (a dependency of dvc, in the lock)
    import tomlkit as tomllib

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "sdmb-plugin-example"
METHOD = "spiking-mlp"
WORKFLOW_FILES = ("Snakefile", "params.yaml", "paper/reported.csv")


def _example_project() -> dict:
    return tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]


def _dist_info(site: Path, name: str, version: str, entry_points: dict[str, str]) -> Path:
    """What pip writes for an installed distribution, as far as importlib.metadata reads it."""
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = [f"{method} = {target}" for method, target in entry_points.items()]
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\n" + "\n".join(lines) + "\n")
    return site


def _example_site(site: Path) -> Path:
    project = _example_project()
    return _dist_info(site, project["name"], project["version"], project["entry-points"][ENTRY_POINT_GROUP])


def _env(*paths: Path) -> dict:
    """The environment of a subprocess that sees these folders first, then this checkout."""
    entries = [str(p) for p in paths] + [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(entries)}


def _sdmb(*args: str, env: dict, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    command = [sys.executable, "-c", "from sdmb.cli import main; main()", *args]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)


def _assert_one_sentence_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    message = result.stderr.strip()
    assert message.startswith("sdmb: error: ") and "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, message


# ------------------------------------------------------------------------------ discovery and errors
def test_example_plugin_is_listed_with_its_package(tmp_path):
    result = _sdmb("methods", env=_env(_example_site(tmp_path), EXAMPLE))
    assert result.returncode == 0, result.stderr
    line = next(line for line in result.stdout.splitlines() if line.split()[0] == METHOD)
    assert line.split()[1:4] == ["spiking", "sdmb-plugin-example", _example_project()["version"]]
    assert "bc" in result.stdout.split()  # the built-in methods are still there


def test_a_plugin_that_fails_to_import_is_named(tmp_path):
    package = tmp_path / "src" / "broken_sdmb_plugin"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("import a_module_that_is_not_installed\n")
    site = _dist_info(tmp_path / "site", "broken-sdmb-plugin", "1.0", {"broken-method": "broken_sdmb_plugin:SPEC"})
    env = _env(site, tmp_path / "src")
    _assert_one_sentence_error(
        _sdmb("methods", env=env), "'broken-sdmb-plugin'", "'broken-method = broken_sdmb_plugin:SPEC'",
        "ModuleNotFoundError", "a_module_that_is_not_installed", "pip uninstall broken-sdmb-plugin",
    )
    # Only what needs the broken method stops: a profile of built-in methods still plans (and runs).
    assert _sdmb("--profile", "smoke", "plan", env=env).returncode == 0


def test_a_plugin_that_takes_a_builtin_name_is_named(tmp_path):
    site = _dist_info(tmp_path, "clashing-plugin", "0.3", {"bc": "sdmb_plugin_example:SPIKING_MLP"})
    result = _sdmb("methods", env=_env(site, EXAMPLE))
    _assert_one_sentence_error(result, "'clashing-plugin'", "'bc = sdmb_plugin_example:SPIKING_MLP'", "built-in method")


def test_two_plugins_that_take_the_same_name_are_both_named(tmp_path):
    _example_site(tmp_path)
    site = _dist_info(tmp_path, "another-plugin", "2.0", {METHOD: "another_plugin:SPEC"})
    result = _sdmb("--profile", "smoke", "plan", env=_env(site, EXAMPLE))
    _assert_one_sentence_error(result, "'sdmb-plugin-example'", "'another-plugin'", f"'{METHOD}'")


def test_an_entry_point_must_name_its_methodspec(tmp_path):
    site = _dist_info(tmp_path, "renamed-plugin", "1.0", {"other-name": "sdmb_plugin_example:SPIKING_MLP"})
    result = _sdmb("methods", env=_env(site, EXAMPLE))
    _assert_one_sentence_error(result, "'renamed-plugin'", "'other-name'", f"'{METHOD}'", "same name")


# ------------------------------------------------------------------------------ the model itself
def test_example_model_is_measured_as_a_spiking_model(monkeypatch):
    """Its LIF layers are found by the recorder; its Linear layers after a LIF cost SOPs, in table 4's components."""
    monkeypatch.syspath_prepend(str(EXAMPLE))
    from sdmb.running.energy import COMPONENTS, measure_energy
    from sdmb.models.methods import Batch, Dims, build_config
    from sdmb_plugin_example import SPIKING_MLP

    torch.manual_seed(0)
    model = SPIKING_MLP.build(build_config(SPIKING_MLP, {"hidden_dim": 16, "n_hidden": 2}), Dims(4, 2, 50))
    n = 32
    batch = Batch(torch.randn(n, 1, 4), torch.rand(n, 1, 2) * 2 - 1, torch.zeros(n, 1), torch.rand(n, 1, 1),
                  torch.zeros(n, 1, dtype=torch.long), torch.ones(n, 1))
    loss, terms = model.loss(batch, 0.0)
    loss.backward()
    assert math.isfinite(terms["action_loss"]) and model.embed.weight.grad.abs().sum() > 0  # surrogate gradients flow

    energy = measure_energy(model, batch)
    assert set(energy["firing_rates"]) == {"hidden.0.lif", "hidden.1.lif", "out_lif"}
    assert all(0.0 < r["rate"] < 1.0 for r in energy["firing_rates"].values())
    layers = energy["per_layer"]
    assert {name: (layer["component"], layer["input"]) for name, layer in layers.items()} == {
        "embed": ("embedding", "real"), "hidden.0.fc": ("mlp", "spikes"), "hidden.1.fc": ("mlp", "spikes"),
        "head": ("prediction-head", "spikes"),
    }
    assert set(energy["components"]) == {*COMPONENTS, "total"}  # nothing left in "other"
    assert energy["counts"]["embedding"]["mac"] == 16 * (4 + 1)  # one real-valued [s, R] -> D per inference
    assert 0 < energy["counts"]["mlp"]["sop"] < 2 * 16 * 16 * 4  # fewer accumulates than the dense T * D^2 per layer


# ------------------------------------------------------------------------------ end to end
def _params_with_plugin() -> dict:
    """The smoke profile with the plugin's method beside one baseline, hyperparameters as any method's."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["methods"][METHOD] = {
        "model": {"hidden_dim": 256, "n_hidden": 2, "time_steps": 4},  # reference values
        "train": {"batch_size": 64, "lr": 1.0e-3, "weight_decay": 0.0, "schedule": "constant", "grad_clip": 1.0},
    }
    smoke = params["profiles"]["smoke"]
    smoke["methods"] = ["bc", METHOD]
    smoke.setdefault("overrides", {})[METHOD] = {"model": {"hidden_dim": 32}}  # the profile's override reaches it
    # a tiny behaviour learner and dataset (as tests/test_kill.py's): this test reads the reports, not the scores
    smoke["generation"] = {"domains": {"pendulum": {"total_timesteps": 2048, "eval_every": 1024, "eval_episodes": 2,
                                                    "dataset_steps": 1000, "random_episodes": 2}}}
    return params


def _only(workdir: Path, pattern: str) -> Path:
    found = sorted(workdir.glob(pattern))  # wherever the profile's layout puts it
    assert len(found) == 1, f"expected one {pattern} in {workdir}, found {found}"
    return found[0]


@pytest.mark.slow
def test_smoke_profile_with_the_plugin_method(tmp_path):
    workdir = tmp_path / "workflow"
    for name in WORKFLOW_FILES:
        (workdir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, workdir / name)
    (workdir / "params.yaml").write_text(yaml.safe_dump(_params_with_plugin(), sort_keys=False))
    env = _env(_example_site(tmp_path / "site"), EXAMPLE)

    result = subprocess.run(["snakemake", "--cores", "2", "--config", "profile=smoke"], cwd=workdir, env=env,
                            capture_output=True, text=True)
    assert result.returncode == 0, f"snakemake failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"

    metrics = json.loads(_only(workdir, f"**/runs/pendulum-medium/{METHOD}/seed0/metrics.json").read_text())
    assert metrics["config"]["model"]["hidden_dim"] == 32 and metrics["train"]["steps"] == 300
    assert set(metrics["firing_rates"]) == {"hidden.0.lif", "hidden.1.lif", "out_lif"}
    energy = json.loads(_only(workdir, f"**/runs/pendulum-medium/{METHOD}/seed0/energy.json").read_text())
    assert energy["counts"]["mlp"]["sop"] > 0 and energy["counts"]["mlp"]["mac"] == 0  # measured on rollouts

    rows = list(csv.DictReader(_only(workdir, "**/tables.csv").open()))
    mine = [r for r in rows if r["method"] == METHOD]
    # The same statistics as the baseline it ran beside (scores, aggregates), plus table 4.
    shape = lambda method: {(r["table"], r["statistic"], r["protocol"]) for r in rows  # noqa: E731
                            if r["method"] == method and r["table"] != "4"}
    assert shape(METHOD) == shape("bc") and shape(METHOD)
    scores = [r for r in mine if r["statistic"] == "mean over seeds"]
    assert {r["protocol"] for r in scores} == {"last", "best", "last3"}
    assert all(r["task"] == "pendulum-medium" and r["n_seeds"] == "1" and math.isfinite(float(r["mean"])) for r in scores)
    energy_rows = {r["component"]: r for r in mine if r["table"] == "4"}
    assert {"embedding", "mlp", "prediction-head", "total"} <= set(energy_rows)
    assert float(energy_rows["total"]["mean"]) == pytest.approx(energy["components"]["total"], rel=1e-5)
    assert float(energy_rows["mlp"]["mean"]) > 0 and energy_rows["total"]["n_seeds"] == "1"
    assert METHOD in _only(workdir, "**/tables.md").read_text()

    # dvc.yaml for the same profile: the plugin's training depends on the plugin's own source.
    subprocess.run(["dvc", "init", "--no-scm", "-q"], cwd=workdir, check=True)  # dvc-yaml writes its plot templates into .dvc/
    assert _sdmb("--profile", "smoke", "dvc-yaml", "--output", "dvc.yaml", env=env, cwd=workdir).returncode == 0
    stages = yaml.safe_load((workdir / "dvc.yaml").read_text())["stages"]
    deps = stages[f"train-pendulum-medium-{METHOD}-seed0"]["deps"]
    assert str((EXAMPLE / "sdmb_plugin_example").resolve()) in deps and "sdmb/models/spiking.py" in deps
