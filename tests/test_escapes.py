"""No input escapes its tree (issue 41, items 1 and 2), tried as an attacker would.

- No shell from data: a root holding `$(...)`, backticks, quotes and a space runs the availability job
  through Snakemake with nothing executed; a newline is refused in one sentence.
- A tree never leaves its place: a profile named `.`, `../../../ELSEWHERE/escaped`, an absolute path,
  300 characters or shell syntax; `paths.profiles_root` of `..`, `/` or an absolute path; a root at a
  system folder, the home folder, a folder holding the repository, its .git or .dvc, another profile's
  tree: each refused with one `sdmb: error:` sentence and exit 2, by the `sdmb` command (its entry point
  in this process, and once as a program) and by Snakemake, writing nothing.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from sdmb.cli import main
from smoke_repo import ENV, ROOT
from test_integrity import one_sentence_error

ESCAPING_NAMES = [".", "..", "../../../ELSEWHERE/escaped", "{tmp}/escaped", "p" * 300, "smoke x",
                  "s$(touch INJECTED)", "s`touch INJECTED`", "s'q\"", "s\nn", "Smoke"]


def repository(folder: Path, profiles_root: str = "out", profile: str | None = None) -> Path:
    """A clone's workflow files in `folder`, with an extra profile (the smoke profile's settings) named `profile`."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(ROOT / "Snakefile", folder / "Snakefile")
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["paths"]["profiles_root"] = profiles_root
    if profile is not None:
        params["profiles"][profile] = params["profiles"]["smoke"]
    (folder / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return folder


def refused_here(capsys, *argv: str) -> str:
    """`sdmb ARGV` run through its entry point in this process: exit 2 and one sentence, nothing else on stderr."""
    with pytest.raises(SystemExit) as exited:
        main(list(argv))
    err = capsys.readouterr().err
    assert exited.value.code == 2, err
    assert err.count("sdmb: error: ") == 1 and err.startswith("sdmb: error: ") and err.count("\n") == 1, err
    return err


def files_under(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")}


@pytest.mark.parametrize("name", ESCAPING_NAMES, ids=repr)
def test_a_profile_name_that_is_not_one_safe_folder_name_is_refused(tmp_path, monkeypatch, capsys, name):
    name = name.replace("{tmp}", str(tmp_path))  # an absolute path, where a failure would write nothing else
    repo = repository(tmp_path / "repo", profile=name)
    monkeypatch.chdir(repo)
    before = files_under(tmp_path)
    for argv in (["--profile", name, "tables"], ["--profile", "smoke", "plan"], ["--profile", name, "dvc-yaml"]):
        assert "is not a safe profile name" in refused_here(capsys, *argv)  # also when another profile runs
    assert files_under(tmp_path) == before


@pytest.mark.parametrize("profiles_root", ["..", "/", "/tmp/sdmb-escaped-root-of-profiles", "out/../..", ".", "./", ".git/out"])
def test_profiles_root_stays_inside_the_repository(tmp_path, monkeypatch, capsys, profiles_root):
    monkeypatch.chdir(repository(tmp_path / "repo", profiles_root=profiles_root))
    before = files_under(tmp_path)
    assert "paths.profiles_root" in refused_here(capsys, "--profile", "smoke", "plan")
    assert files_under(tmp_path) == before


@pytest.fixture
def clone(tmp_path, monkeypatch) -> Path:
    """A repository in tmp/repo, with a home folder of its own beside it."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "home").mkdir()
    repo = repository(tmp_path / "repo")
    monkeypatch.chdir(repo)
    return repo


@pytest.mark.parametrize("root, phrase", [
    ("/", "is the system folder /"),
    ("/etc", "lies in the system folder /etc"),
    ("/usr/local/tree", "lies in the system folder /usr"),
    ("/tmp", "is the system folder /tmp"),
    ("../home", "is your home folder itself"),
    ("..", "holds the repository"),
    (".git", "lies in the repository's own .git"),
    (".git/objects/tree", "lies in the repository's own .git"),
    (".dvc/cache", "lies in the repository's own .dvc"),
    ("a\nb", "holds a control character"),
    ("tree{task}", "holds a brace"),
    ("t" * 300, "longer than 255 bytes"),
    ("out/quick", "lies in the tree of profile 'quick'"),
])
def test_a_root_onto_a_system_folder_or_another_tree_is_refused(clone, capsys, root, phrase):
    before = files_under(clone.parent)
    assert phrase in refused_here(capsys, "--profile", "smoke", "--root", root, "plan")
    assert phrase in refused_here(capsys, "--profile", "smoke", "reproduce", "--compare-only", "--into", root)
    assert phrase in refused_here(capsys, "--profile", "smoke", "--root", root, "resume", "--tasks", "no-such-task")
    assert files_under(clone.parent) == before


def test_a_root_through_a_symbolic_link_is_judged_where_it_leads(clone, capsys):
    (clone / "innocent").symlink_to("/etc")
    assert "lies in the system folder /etc" in refused_here(capsys, "--profile", "smoke", "--root", "innocent", "plan")


def test_a_root_of_ones_own_is_taken(clone, capsys, tmp_path):
    for root in ("reproductions/smoke", str(tmp_path / "elsewhere" / "tree"), str(tmp_path / "home" / "trees" / "x")):
        with pytest.raises(SystemExit) as exited:
            main(["--profile", "smoke", "--root", root, "plan"])
        printed = capsys.readouterr()
        assert exited.value.code == 0 and '"profile": "smoke"' in printed.out, printed.err


def test_the_sdmb_program_refuses_a_system_root_with_exit_2(tmp_path):
    repo = repository(tmp_path / "repo")
    done = subprocess.run(["sdmb", "--profile", "smoke", "--root", "/etc", "plan"], cwd=repo, capture_output=True,
                          text=True, env=ENV)
    assert "lies in the system folder /etc" in one_sentence_error(done)


# ------------------------------------------------------------------------------------------ Snakemake
NASTY = "tree with space $(touch {dir}/INJECTED) `touch {dir}/TICKED` 'single' \"double\" ;touch {dir}/SEMI"


def _snakemake(repo: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["snakemake", "--cores", "1", *args], cwd=repo, capture_output=True, text=True, env=ENV,
                          timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize("nasty", [NASTY, "line\n$(touch {dir}/INJECTED)"], ids=["quotes", "newline"])
def test_a_root_holding_shell_syntax_runs_the_availability_job_and_executes_nothing(tmp_path, nasty):
    """The issue's command, `snakemake --cores 1 'X/results/availability.json' --config profile=smoke 'root=X'`
    (Snakemake's --config reads a newline as a space, as YAML does: that root runs the job too)."""
    repo, dir = repository(tmp_path / "repo"), tmp_path / "dir"
    dir.mkdir()
    root = dir / nasty.format(dir=dir)
    target = [f"{root}/results/availability.json"] if "\n" not in nasty else ["--until", "availability"]
    done = _snakemake(repo, *target, "--config", "profile=smoke", f"root={root}")
    assert done.returncode == 0, done.stderr[-3000:]
    made = Path(str(root).replace("\n", " "))
    assert (made / "results" / "availability.json").is_file()
    assert [p.name for p in dir.iterdir()] == [made.relative_to(dir).parts[0]]  # no INJECTED, TICKED, SEMI
    assert sorted(p.name for p in repo.iterdir() if not p.name.startswith(".")) == ["Snakefile", "params.yaml"]


@pytest.mark.slow
@pytest.mark.parametrize("config, phrase", [
    (["profile=s$(touch {dir}/INJECTED)"], "is not a safe profile name"),
    (["profile=smoke", "root=/etc"], "lies in the system folder /etc"),
])
def test_snakemake_refuses_what_the_sdmb_command_refuses(tmp_path, config, phrase):
    dir = tmp_path / "dir"
    dir.mkdir()
    config = [entry.format(dir=dir) for entry in config]
    repo = repository(tmp_path / "repo", profile=config[0].removeprefix("profile="))
    done = _snakemake(repo, "-n", "--config", *config)
    assert phrase in one_sentence_error(done)
    assert list(dir.iterdir()) == []
