"""Bounded settings (issue 41, item 4): YAML aliases, `base:` chains and nesting are bounded before anything
walks params.yaml; seeds lie in [0, 2^32), counts and batches below stated maxima, duplicate checks are
linear; a full disk while saving is one sentence. Property tests feed generated params.yaml edits and CLI
values to `sdmb` in-process: each ends with exit 0 or one `sdmb: error:` sentence (exit 2), never a
traceback, within a time limit, writing nothing outside its temporary folder."""

import contextlib
import copy
import errno
import io
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir

from sdmb.cli import main
from sdmb.core.bounds import MAX_BASE_DEPTH, MAX_BATCH, MAX_LIST, MAX_NESTING, MAX_REPEATED, SEED_LIMIT, check_shape, load_yaml
from sdmb.core.errors import UserError
from sdmb.pipeline.config import get_profile, load_params, run_settings, validate_params
from sdmb.running import checkpoints

ROOT = Path(__file__).resolve().parents[1]
PARAMS_TEXT = (ROOT / "params.yaml").read_text()
PARAMS = load_params(ROOT / "params.yaml")
SMOKE_LINE = "    overrides:\n      dt: {model: {embed_dim: 32, n_layer: 1, context_length: 10}}\n"  # the smoke profile's
assert PARAMS_TEXT.count(SMOKE_LINE) == 1


def smoke_sweeps(node: str) -> str:
    """params.yaml with the smoke profile sweeping bc's hidden_dim over `node` (YAML text)."""
    return PARAMS_TEXT.replace(SMOKE_LINE, f"    sweeps: {{bc: {{hidden_dim: {node}}}}}\n{SMOKE_LINE}")


def refused(params: dict) -> str:
    with pytest.raises(UserError) as caught:
        validate_params(params)
    return str(caught.value)


def edited(edit) -> dict:
    params = copy.deepcopy(PARAMS)
    edit(params)
    return params


# ------------------------------------------------------------------------------------------ aliases
def alias_bomb(width: int = 9, levels: int = 10) -> str:
    """`width`^`levels` strings in a few hundred bytes of YAML: each level lists `width` aliases of the one below."""
    node = "&a0 [" + ", ".join(['"lol"'] * width) + "]"
    for level in range(1, levels):
        node = f"&a{level} [{node}, " + ", ".join([f"*a{level - 1}"] * (width - 1)) + "]"
    return node


BOMBS = {  # the two places: a sweep's values and a generation's hyperparameters
    "sweeps": (SMOKE_LINE, f"    sweeps: {{bc: {{hidden_dim: {alias_bomb()}}}}}\n{SMOKE_LINE}",
               "profiles.smoke.sweeps.bc.hidden_dim["),
    "hyperparameters": ("calibration_tolerance: 0.25,",
                        f"calibration_tolerance: 0.25, hyperparameters: {{policy_kwargs: {{net_arch: {alias_bomb()}}}}},",
                        "generation.domains.pendulum.hyperparameters.policy_kwargs.net_arch["),
}


def bombed(tmp_path: Path, where: str) -> Path:
    anchor, replacement, _ = BOMBS[where]
    assert PARAMS_TEXT.count(anchor) == 1
    path = tmp_path / "params.yaml"
    path.write_text(PARAMS_TEXT.replace(anchor, replacement))
    return path


@pytest.mark.parametrize("where", sorted(BOMBS))
def test_an_alias_bomb_is_refused_in_one_sentence_within_5_s(tmp_path, where):
    started = time.perf_counter()
    message = refused(load_params(bombed(tmp_path, where)))
    assert time.perf_counter() - started < 5
    assert message.startswith(BOMBS[where][2]), message
    assert f"YAML aliases repeat more than {MAX_REPEATED:,} values by here" in message
    assert "write the value out in full" in message


def test_the_cli_refuses_an_alias_bomb_with_exit_2(tmp_path):
    """Through `sdmb --profile smoke plan` (a fresh process: imports take most of its time)."""
    bombed(tmp_path, "sweeps")
    result = subprocess.run([sys.executable, "-m", "sdmb.cli", "--profile", "smoke", "plan"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("sdmb: error: profiles.smoke.sweeps.bc.hidden_dim[")


def test_small_aliases_pass_and_a_self_reference_is_refused():
    """The repository's own `train: *fp32` repeats a one-key mapping: allowed, as are merge keys."""
    fp32 = {"bf16": False}
    validate_params(edited(lambda p: p["profiles"]["smoke"]["overrides"].update(bc={"train": fp32}, dt={"train": fp32})))
    looped: list = []
    looped.append(looped)
    with pytest.raises(UserError, match=r"^sweeps\.bc\.hidden_dim\[0\]: a YAML alias here refers to the list"):
        check_shape({"sweeps": {"bc": {"hidden_dim": looped}}})


def test_a_merge_key_bomb_loads_in_linear_time(tmp_path):
    """Merges of merges copy their entries once per use in PyYAML (9^24 here); sdmb's loader keeps one per key."""
    lines = ["a0: &a0 {k0: 0, k1: 1}"] + [f"a{i}: &a{i} {{<<: [{', '.join([f'*a{i - 1}'] * 9)}]}}" for i in range(1, 25)]
    (tmp_path / "merges.yaml").write_text("\n".join(lines) + "\n")
    started = time.perf_counter()
    assert load_yaml((tmp_path / "merges.yaml").read_text(), "merges.yaml")["a24"] == {"k0": 0, "k1": 1}
    assert time.perf_counter() - started < 5


# ------------------------------------------------------------------------------------ depth and nesting
def chain_of_bases(length: int) -> dict:
    """`length` profiles, each based on the one before, the first on smoke."""
    def edit(params):
        profiles = params["profiles"]
        for i in range(length):
            profiles[f"chain{i}"] = {"base": f"chain{i - 1}" if i else "smoke"}
    return edited(edit)


def test_a_deep_base_chain_is_refused_in_one_sentence():
    message = refused(chain_of_bases(2000))
    assert f"its chain of bases is more than {MAX_BASE_DEPTH} profiles long" in message
    assert get_profile(chain_of_bases(MAX_BASE_DEPTH), f"chain{MAX_BASE_DEPTH - 1}").tasks == ("pendulum-medium",)


def test_a_base_that_is_not_a_name_is_refused():
    assert refused(edited(lambda p: p["profiles"]["smoke"].update(base=["quick"]))).startswith(
        "profiles.smoke.base: '['quick']' is not a profile")


def nested(depth: int):
    value: list = []
    for _ in range(depth - 1):
        value = [value]
    return value


def test_deep_nesting_is_refused_in_one_sentence(tmp_path):
    """5000 levels: as a loaded object (Snakemake's configfile) and as text (sdmb's loader), no RecursionError."""
    message = refused(edited(lambda p: p["profiles"]["smoke"].update(sweeps={"bc": {"hidden_dim": nested(5000)}})))
    assert message.startswith("profiles.smoke.sweeps.bc.hidden_dim[0]") and f"nest more than {MAX_NESTING} levels" in message
    path = tmp_path / "params.yaml"
    path.write_text(smoke_sweeps("[" * 5000 + "]" * 5000))
    with pytest.raises(UserError, match=rf"nests settings more than {MAX_NESTING} levels deep near line \d+"):
        load_params(path)
    check_shape({"a": nested(MAX_NESTING - 1)})  # the root mapping is a level too


# ---------------------------------------------------------------------------------- seeds, counts, sizes
def test_a_huge_seeds_list_is_refused_by_its_length_cap_at_once():
    started = time.perf_counter()
    message = refused(edited(lambda p: p["profiles"]["smoke"].update(seeds=list(range(100_000)))))
    assert time.perf_counter() - started < 1
    assert message == f"profiles.smoke.seeds: lists 100,000 entries, more than the {MAX_LIST:,} allowed; list fewer."


def test_the_duplicate_check_is_linear():
    started = time.perf_counter()
    message = refused(edited(lambda p: p["profiles"]["smoke"].update(seeds=[*range(MAX_LIST - 1), 0])))
    assert message == "profiles.smoke.seeds: 0 is listed twice; list each once."
    validate_params(edited(lambda p: p["profiles"]["smoke"].update(seeds=list(range(MAX_LIST)))))
    assert time.perf_counter() - started < 5


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.update(seeds=[SEED_LIMIT]), f"profiles.smoke.seeds[0]: expected less than {SEED_LIMIT:,}, got {SEED_LIMIT}."),
    (lambda s: s.update(seeds=[10**23]), f"profiles.smoke.seeds[0]: expected less than {SEED_LIMIT:,}, got {10**23}."),
    (lambda s: s["evaluation"].update(seed=SEED_LIMIT), "profiles.smoke.evaluation.seed: expected less than 4,294,967,296"),
    (lambda s: s["train"].update(batch_size=MAX_BATCH + 1), f"profiles.smoke.train.batch_size: expected at most {MAX_BATCH:,}, got"),
    (lambda s: s["train"].update(steps=10**20), "profiles.smoke.train.steps: expected at most 1,000,000,000, got"),
    (lambda s: s.update(bootstrap_reps=10**9), "profiles.smoke.bootstrap_reps: expected at most 100,000, got"),
])
def test_every_integer_has_an_upper_bound(edit, message):
    assert refused(edited(lambda p: edit(p["profiles"]["smoke"]))).startswith(message)
    validate_params(edited(lambda p: p["profiles"]["smoke"].update(seeds=[SEED_LIMIT - 1])))


def cli_error(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit) as exited:
        main(list(argv))
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sdmb: error: ") and "Traceback" not in err
    return err


@pytest.mark.parametrize("seed", [10**23, SEED_LIMIT])
def test_a_cli_seed_past_2_32_is_one_sentence(capsys, monkeypatch, tmp_path, seed):
    monkeypatch.chdir(tmp_path)
    err = cli_error(capsys, "--params", str(ROOT / "params.yaml"), "--profile", "smoke", "train", "pendulum-medium", "bc", str(seed))
    assert f"the seed must be less than 2^32 = {SEED_LIMIT}, not '{seed}'" in err


@pytest.mark.parametrize("method, message", [
    ("bc@batch_size=1e20", "methods.bc@batch_size=1e20.train.batch_size: expected a positive integer, got '1e20'"),
    ("bc@batch_size=1.0e+20", "methods.bc@batch_size=1.0e+20.train.batch_size: expected a positive integer, got 1e+20."),
    (f"bc@batch_size={10**20}", f"methods.bc@batch_size={10**20}.train.batch_size: expected at most {MAX_BATCH:,}"),
    ("bc@hidden_dim=1.5", "methods.bc@hidden_dim=1.5.model.hidden_dim: expected a positive integer, got 1.5."),
])
def test_a_variant_override_out_of_range_is_one_sentence(capsys, monkeypatch, tmp_path, method, message):
    """Named on the command line (no profile lists it), in a profile's methods, and when its settings are merged."""
    monkeypatch.chdir(tmp_path)
    assert message in cli_error(capsys, "--params", str(ROOT / "params.yaml"), "--profile", "smoke", "train",
                                "pendulum-medium", method, "0")
    assert message in refused(edited(lambda p: p["profiles"]["smoke"]["methods"].append(method)))
    with pytest.raises(UserError, match="^" + re.escape(message)):
        run_settings(PARAMS, get_profile(PARAMS, "smoke"), method)


# --------------------------------------------------------------------------------------- a full disk
@pytest.mark.parametrize("fault", [
    RuntimeError("[enforce fail at inline_container.cc:626] . PytorchStreamWriter failed writing file data/0: file write failed"),
    OSError(errno.ENOSPC, "No space left on device"),
])
def test_a_full_disk_while_saving_is_one_sentence_and_leaves_no_file(tmp_path, monkeypatch, fault):
    def half_written(payload, target):
        Path(target).write_bytes(b"PK\x03\x04 partial")
        raise fault

    monkeypatch.setattr(torch, "save", half_written)
    with pytest.raises(UserError, match=r"^cannot save .*state\.pt \(.*\): free space on its disk"):
        checkpoints.save_plain({"step": 1}, tmp_path / "run" / "state.pt")
    assert [p.name for p in (tmp_path / "run").iterdir()] == []


def test_another_fault_while_saving_keeps_its_traceback(tmp_path, monkeypatch):
    def broken(payload, target):
        raise RuntimeError("a bug")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        checkpoints.save_plain({"step": 1}, tmp_path / "state.pt")


# ------------------------------------------------------------------------------------- property tests
WRITES: list | None = None  # while an example runs: every path the process opens for writing or creates


def _audit(event: str, args: tuple) -> None:
    if WRITES is None:
        return
    if event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
        mode, flags = args[1], args[2]
        if (isinstance(mode, str) and any(c in mode for c in "wax+")) or (mode is None and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)):
            WRITES.append(args[0])
    elif event in ("os.mkdir", "os.rename", "os.remove", "os.rmdir", "os.symlink", "os.link", "shutil.rmtree"):
        WRITES.append(args[0])
        if event in ("os.rename", "os.symlink", "os.link"):
            WRITES.append(args[1])


sys.addaudithook(_audit)


def run_sdmb(argv: list[str], params_text: str | None = None) -> tuple[int, str]:
    """`sdmb ARGV` in-process in a fresh temporary folder: (exit status, stderr), with every write checked."""
    global WRITES
    with tempfile.TemporaryDirectory() as folder:
        here = Path(folder).resolve()
        (here / "params.yaml").write_text(PARAMS_TEXT if params_text is None else params_text)
        previous, WRITES = os.getcwd(), []
        err = io.StringIO()
        started = time.perf_counter()
        try:
            os.chdir(here)
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
                try:
                    main(argv)
                    code = 0
                except SystemExit as exited:
                    code = exited.code
        finally:
            os.chdir(previous)
            writes, WRITES = WRITES, None
        assert time.perf_counter() - started < 10, f"sdmb {argv} took {time.perf_counter() - started:.1f} s"
        outside = [w for w in map(os.fsdecode, writes) if not _inside(here, w) and "__pycache__" not in w]
        assert not outside, f"sdmb {argv} wrote outside its folder: {outside}"
    message = err.getvalue()
    assert code in (0, 2), (code, message)
    if code == 2:
        assert message.count("\n") == 1 and message.startswith("sdmb: error: "), message
    assert "Traceback" not in message
    return code, message


def _inside(folder: Path, path: str) -> bool:
    return Path(os.path.abspath(folder / path)).is_relative_to(folder)


PATHS_TEXT = st.text(alphabet="ab.-_/\\~$`'\" \n*&:{}[]@=", max_size=12)
PLAIN = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.sampled_from([0, 1, -1, SEED_LIMIT - 1, SEED_LIMIT, MAX_BATCH, MAX_BATCH + 1, 10**9, 10**9 + 1, 10**23]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf, 1e308, 1e-320]),
    PATHS_TEXT, st.sampled_from(["1e20", "1.0e-4", "..", "/", "../../escaped", "auto", "cuda:0", "smoke", "bc", "pendulum-medium"]),
)
VALUES = st.recursive(PLAIN, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(PATHS_TEXT, inner, max_size=3),
                      max_leaves=8)
SMOKE = PARAMS["profiles"]["smoke"]
WHERE = [  # (section path, the keys found there): a value replaces one of them or joins as a new key
    (("profiles", "smoke"), [*SMOKE, "base", "sweeps", "generation"]),
    (("profiles", "smoke", "train"), ["steps", "batch_size", "lr", "eval_every", "eval_episodes", "bf16", "schedule"]),
    (("profiles", "smoke", "evaluation"), ["episodes", "seed", "obs_noise", "max_episode_steps"]),
    (("profiles", "smoke", "overrides", "dt", "model"), ["embed_dim", "n_layer", "n_head", "context_length"]),
    (("methods", "bc", "train"), ["batch_size", "lr", "grad_clip"]),
    (("methods", "bc", "model"), ["hidden_dim", "n_hidden", "dropout"]),
    (("energy",), ["e_mac_pj", "episodes", "max_steps"]),
    (("paths",), ["frozen_profile", "profiles_root"]),
    (("generation", "domains", "pendulum"), ["total_timesteps", "dataset_steps", "seed", "hyperparameters"]),
    ((), ["profile", "device", "profiles"]),
]


@st.composite
def params_edits(draw) -> str:
    """params.yaml after 1-3 edits: a generated value at a known or new key, some shared (YAML aliases once dumped)."""
    params = copy.deepcopy(PARAMS)
    shared = draw(st.lists(st.integers(), min_size=1, max_size=3))
    for _ in range(draw(st.integers(1, 3))):
        section_path, keys = draw(st.sampled_from(WHERE))
        section = params
        for key in section_path:
            section = section.setdefault(key, {}) if isinstance(section, dict) else section
        if not isinstance(section, dict):
            continue
        key = draw(st.sampled_from(keys) | PATHS_TEXT)
        section[key] = draw(VALUES | st.just(shared) | st.sampled_from([[shared] * 9, {"a": shared, "b": shared}]))
    return yaml.safe_dump(params, sort_keys=False, allow_unicode=True)


set_hypothesis_home_dir(tempfile.mkdtemp(prefix="sdmb-hypothesis-"))  # its caches stay out of the checkout
PROPERTY = settings(max_examples=160, deadline=10_000, derandomize=True, database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@PROPERTY
@given(params_edits())
def test_any_params_edit_ends_in_exit_0_or_one_sentence(text):
    run_sdmb(["--profile", "smoke", "plan", "--output", "plan.json"], text)


SEEDS = st.one_of(st.integers(-(10**25), 10**25).map(str), st.sampled_from([str(SEED_LIMIT), str(SEED_LIMIT - 1), "1e3", "", "0x10", "٣"]),
                  PATHS_TEXT)
METHODS = st.one_of(st.sampled_from(["bc", "dt", "sdmb", "nosuch"]),
                    st.builds(lambda key, value: f"bc@{key}={value}", st.sampled_from(["batch_size", "steps", "hidden_dim", "lr", "x"]),
                              st.sampled_from(["1e20", "1.0e+20", str(10**20), "-1", "0", ".nan", ".inf", "null", "true"]) | PATHS_TEXT),
                    PATHS_TEXT)


@settings(PROPERTY, max_examples=80)
@given(st.sampled_from(["train", "evaluate", "energy"]), st.sampled_from(["pendulum-medium", "hopper-medium", "../x"]) | PATHS_TEXT,
       METHODS, SEEDS)
def test_any_cli_run_values_end_in_exit_0_or_one_sentence(command, task, method, seed):
    code, _ = run_sdmb(["--profile", "smoke", command, task, method, seed])
    assert code == 2  # nothing is trained here: no dataset, no checkpoint in the fresh folder
