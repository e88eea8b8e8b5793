"""The command line: bad input ends with one clear sentence and exit status 2, never a traceback."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def sdmb(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "sdmb.cli", *args], cwd=cwd, capture_output=True, text=True)


def _assert_one_sentence_error(result, *fragments):
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("sdmb: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


def test_unknown_task():
    _assert_one_sentence_error(sdmb("--profile", "smoke", "train", "hopper-mediun", "bc", "0"),
                               "unknown task 'hopper-mediun' (did you mean 'hopper-medium'?)")


def test_a_name_close_to_none_suggests_nothing():
    _assert_one_sentence_error(sdmb("--profile", "smoke", "train", "pendulum-medium", "xyzzy", "0"), "unknown method 'xyzzy': choose")


def test_a_mistyped_method_and_profile_name_their_closest_match():
    _assert_one_sentence_error(sdmb("--profile", "smoke", "train", "pendulum-medium", "pssaa", "0"), "(did you mean 'pssa'?)")
    _assert_one_sentence_error(sdmb("--profile", "smok", "plan"), "unknown profile 'smok' (did you mean 'smoke'?)")


def test_unknown_method():
    _assert_one_sentence_error(sdmb("--profile", "smoke", "train", "pendulum-medium", "cql", "0"), "unknown method 'cql'", "bc")


def test_unknown_profile():
    _assert_one_sentence_error(sdmb("--profile", "huge", "plan"), "unknown profile 'huge'", "smoke")


def test_missing_params_file(tmp_path):
    _assert_one_sentence_error(sdmb("--params", str(tmp_path / "none.yaml"), "plan"), "none.yaml not found")


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("profile: [quick\n", "not valid YAML"),
        ("- just\n- a list\n", "must be a mapping"),
        ("profile: quick\nprofiles: {}\nmethods: {}\n", "no 'paths' section"),
        ("profile: x\npaths: {frozen_profile: x, profiles_root: out}\nmethods: {bc: {}}\nprofiles: {x: {tasks: [pendulum-medium], methods: [bc], seeds: [zero]}}\n",
         "profiles.x.seeds: expected a list of integers"),
        ("profile: x\npaths: {frozen_profile: x, profiles_root: out}\nmethods: {bc: {}}\nprofiles: {x: {tasks: [], methods: [bc], seeds: [0]}}\n",
         "profiles.x.tasks: expected a non-empty list"),
        ("profile: x\npaths: {frozen_profile: x, profiles_root: out}\nmethods: {bc: {}}\nprofiles: {x: {tasks: [pendulum-medium], methods: [bc], seeds: [0], dataset_sources: [ftp]}}\n",
         "profiles.x.dataset_sources[0]: expected one of"),
    ],
)
def test_malformed_params(tmp_path, text, fragment):
    params = tmp_path / "params.yaml"
    params.write_text(text)
    _assert_one_sentence_error(sdmb("--params", str(params), "plan"), fragment)


def test_unknown_hyperparameter_is_named(tmp_path):
    text = (ROOT / "params.yaml").read_text().replace("model: {hidden_dim: 256, n_hidden: 2}", "model: {hidden_dim: 256, widht: 3}")
    params = tmp_path / "params.yaml"
    params.write_text(text)
    result = sdmb("--params", str(params), "--profile", "smoke", "train", "pendulum-medium", "bc", "0", cwd=tmp_path)
    _assert_one_sentence_error(result, "widht")


def test_missing_dataset_offline_names_the_command(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text((ROOT / "params.yaml").read_text())
    result = sdmb("--params", str(params), "--profile", "smoke", "train", "pendulum-medium", "bc", "0", cwd=tmp_path)
    _assert_one_sentence_error(result, "sdmb --profile smoke dataset pendulum-medium")


def test_lists():
    result = sdmb("tasks")
    assert result.returncode == 0 and "relocate-cloned" in result.stdout and "pendulum-medium" in result.stdout
    assert "bc" in sdmb("methods").stdout.split()


def test_reproduce_without_the_tables_it_compares_with_says_so_before_running_anything(tmp_path):
    """A fresh clone has no smoke tables: the rerun would take minutes and then have nothing to compare with."""
    params = tmp_path / "params.yaml"
    params.write_text((ROOT / "params.yaml").read_text())
    result = sdmb("--params", str(params), "--profile", "smoke", "reproduce", cwd=tmp_path)
    _assert_one_sentence_error(result, "snakemake --cores 2 --config profile=smoke", "sdmb --profile smoke reproduce")
    assert not (tmp_path / "reproductions").exists()
