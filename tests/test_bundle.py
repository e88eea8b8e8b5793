"""Trees and bundles a user meets, tried for real through the `sdmb` command line and Snakemake.

No flag writes into another profile's tree: `--root` / `root=` pointing at the frozen tree, inside it,
at another profile's out/<profile>/ or at a tree whose records name another profile is refused, and a
reproduction is never compared with itself. `sdmb artifacts import` brings a bundle made by
`sdmb artifacts export` into a fresh clone, checked against dvc.lock from git, and leaves it up to
date; a tampered bundle (a member escaping the target, a symbolic link, a changed object with a
consistent SHA256SUMS, a truncated tarball) is refused with one sentence and nothing enters the cache.
"""

from __future__ import annotations

import functools
import http.server
import io
import shutil
import subprocess
import tarfile
import threading
from pathlib import Path

import pytest
import yaml

from sdmb.core.integrity import file_hash
from sdmb.pipeline.artifacts import cached_outputs, object_path
from smoke_repo import ENV, ROOT, run, sdmb
from test_integrity import one_sentence_error

pytestmark = pytest.mark.slow
FROZEN = yaml.safe_load((ROOT / "params.yaml").read_text())["paths"]["frozen_profile"]


def refused(cmd: list[str], cwd: Path, *phrases: str) -> str:
    result = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=ENV)
    line = one_sentence_error(result)
    assert all(phrase in line for phrase in phrases), line
    return line


# ------------------------------------------------------------------------- no tree of another profile
@pytest.fixture(scope="module")
def frozen_tree(tmp_path_factory) -> Path:
    """The repository's workflow files and its committed frozen results (profile FROZEN), no data."""
    work = tmp_path_factory.mktemp("frozen")
    for name in ("Snakefile", "params.yaml"):
        shutil.copy(ROOT / name, work / name)
    for name in ("results", "paper"):
        shutil.copytree(ROOT / name, work / name)
    return work


def _contents(tree: Path) -> dict[str, bytes]:
    return {p.relative_to(tree).as_posix(): p.read_bytes() for p in sorted(tree.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("root, phrase", [
    (".", f"is the tree of the frozen profile '{FROZEN}'"),
    ("results/elsewhere", f"lies inside results/ of the frozen profile '{FROZEN}'"),
    ("out/paper", "lies in the tree of profile 'paper'"),
])
def test_another_profile_cannot_write_the_frozen_tree_nor_another_profiles(frozen_tree, root, phrase):
    before = _contents(frozen_tree)
    refused(sdmb("--root", root, "tables"), frozen_tree, phrase)
    assert _contents(frozen_tree) == before  # the committed tables, manifest, summary and CSVs untouched


def test_snakemake_refuses_another_profiles_tree_the_same_way(frozen_tree):
    before = _contents(frozen_tree)
    refused(["snakemake", "-n", "--cores", "1", "--config", "profile=smoke", "root=."], frozen_tree,
            f"is the tree of the frozen profile '{FROZEN}'")
    assert _contents(frozen_tree) == before


def test_a_tree_whose_records_name_another_profile_is_refused(frozen_tree, tmp_path):
    tree = tmp_path / "reproduction"
    (tree / "results").mkdir(parents=True)
    shutil.copy(frozen_tree / "results/manifest.json", tree / "results/manifest.json")  # "profile": FROZEN
    refused(sdmb("--root", str(tree), "tables"), frozen_tree, f"holds the outputs of profile '{FROZEN}'")


# ------------------------------------------------------------------------- a bundle, imported
@pytest.fixture(scope="module")
def origin(smoke_origin) -> Path:
    return smoke_origin


@pytest.fixture(scope="module")
def bundle(smoke_bundle) -> Path:
    return smoke_bundle


@pytest.fixture
def clone(origin, tmp_path) -> Path:
    """A fresh `git clone` of the origin: the committed .gitignore and dvc.lock, none of the artifacts."""
    run(["git", "clone", "-q", str(origin), str(tmp_path / "clone")], tmp_path)
    return tmp_path / "clone"


def test_compare_only_refuses_to_compare_a_tree_with_itself(origin):
    refused(sdmb("reproduce", "--compare-only", "--into", "."), origin, "is the tree it would be compared with")


def _served(folder: Path):
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


@pytest.mark.parametrize("kind", ["tarball", "folder", "tarball URL", "remote URL"])
def test_an_imported_bundle_leaves_a_fresh_clone_up_to_date(origin, bundle, clone, kind):
    server = _served(bundle.parent)
    url = f"http://127.0.0.1:{server.server_address[1]}"
    source = {"tarball": f"{bundle}.tar.gz", "folder": str(bundle),
              "tarball URL": f"{url}/{bundle.name}.tar.gz", "remote URL": f"{url}/{bundle.name}"}[kind]
    try:
        printed = run(sdmb("artifacts", "import", source), clone).stdout
    finally:
        server.shutdown()
    assert "checked against dvc.lock" in printed
    outputs = [o.path for o in cached_outputs(clone / "dvc.lock", clone / "dvc.yaml")]
    status = run(["dvc", "status", *outputs], clone).stdout
    assert "up to date" in status.lower(), status
    assert all((clone / path).exists() for path in outputs)
    assert run(["git", "status", "--porcelain"], clone).stdout == ""  # nothing left behind, nothing for git
    if kind == "remote URL":
        assert "verify = true" in (clone / ".dvc/config.local").read_text()


# ------------------------------------------------------------------------- tampered bundles, refused
def _tarball(folder: Path, dest: Path, *extra: tuple[tarfile.TarInfo, bytes | None]) -> Path:
    """`folder` as a tarball like export's, plus hand-made members."""
    with tarfile.open(dest, "w:gz") as archive:
        archive.add(folder, arcname=folder.name)
        for member, data in extra:
            archive.addfile(member, io.BytesIO(data) if data is not None else None)
    return dest


def _member(name: str, data: bytes | None = b"x", kind: bytes = tarfile.REGTYPE, link: str = "") -> tuple:
    member = tarfile.TarInfo(name)
    member.type, member.linkname, member.size = kind, link, len(data or b"")
    return member, data


def _changed_object_with_consistent_sums(origin: Path, bundle: Path, tmp: Path) -> Path:
    """The checkpoint's object altered and its SHA256SUMS line rewritten to match: only dvc.lock can tell."""
    copy = tmp / bundle.name
    shutil.copytree(bundle, copy)
    model = next(o for o in cached_outputs(origin / "dvc.lock", origin / "dvc.yaml") if o.path.endswith("model.pt"))
    changed = copy / object_path(model.md5)
    data = changed.read_bytes()
    changed.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    sums = (copy / "SHA256SUMS").read_text().splitlines()
    relative = object_path(model.md5).as_posix()
    (copy / "SHA256SUMS").write_text("\n".join(f"{file_hash(changed)}  {relative}" if line.endswith(relative) else line
                                               for line in sums) + "\n")
    return _tarball(copy, tmp / "changed.tar.gz")


def _truncated(origin: Path, bundle: Path, tmp: Path) -> Path:
    data = Path(f"{bundle}.tar.gz").read_bytes()
    (tmp / "truncated.tar.gz").write_bytes(data[: len(data) // 2])
    return tmp / "truncated.tar.gz"


TAMPERED = {
    "a member escaping the target": (
        lambda origin, bundle, tmp: _tarball(bundle, tmp / "escape.tar.gz", _member("../x")), "would land outside the bundle"),
    "a symbolic link member": (
        lambda origin, bundle, tmp: _tarball(bundle, tmp / "link.tar.gz", _member(
            f"{bundle.name}/files/md5/00/link", None, tarfile.SYMTYPE, "/etc/passwd")), "is a symbolic link"),
    "a changed object with a consistent SHA256SUMS": (
        _changed_object_with_consistent_sums, "does not match the md5 that dvc.lock records"),
    "a truncated tarball": (_truncated, "is not a readable tarball"),
}


@pytest.mark.parametrize("fault", TAMPERED)
def test_a_tampered_bundle_is_refused_and_nothing_enters_the_cache(origin, bundle, clone, tmp_path, fault):
    make, phrase = TAMPERED[fault]
    tarball = make(origin, bundle, tmp_path)
    refused(sdmb("artifacts", "import", str(tarball)), clone, phrase)
    assert not [p for p in (clone / ".dvc").rglob("*") if p.is_file() and "cache" in p.relative_to(clone).parts]
    assert not list((clone / ".dvc").glob(".sdmb-import-*"))  # the staging folder is gone
    assert not (clone / "checkpoints").exists() and not (clone / "data").exists()
    assert not (tmp_path.parent / "x").exists()


def test_a_dvc_lock_edited_after_the_commit_is_no_trust_root(bundle, clone):
    with (clone / "dvc.lock").open("a") as lock:
        lock.write("# edited\n")
    refused(sdmb("artifacts", "import", str(bundle)), clone, "dvc.lock differs from the commit")
    assert not (clone / ".dvc/cache").exists()
