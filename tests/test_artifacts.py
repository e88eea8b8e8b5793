"""The export / pull round trip, for real: a smoke pipeline under `dvc repro` in a scratch git repository,
`sdmb artifacts export`, then fresh clones that `dvc pull` from the bundle (an unpacked tarball, and
an HTTP server) and are up to date, with every artifact passing its integrity check; and an import's limits
(a stalled download, a too-large one, a gzip bomb, SIGTERM, a failed remote), in a scratch DVC repository."""

from __future__ import annotations

import contextlib
import functools
import http.server
import io
import os
import shutil
import tarfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from sdmb.core.errors import UserError

from sdmb.pipeline.artifacts import Output, cached_outputs
from smoke_repo import run, run_in, sdmb

@pytest.fixture(scope="module")
def origin(smoke_origin) -> Path:
    return smoke_origin


@pytest.fixture(scope="module")
def bundle(smoke_bundle) -> Path:
    return smoke_bundle


@pytest.mark.slow  # the smoke pipeline under `dvc repro`
def test_the_bundle_holds_every_cached_output_with_checksums(origin, bundle):
    outputs = cached_outputs(origin / "dvc.lock", origin / "dvc.yaml")
    kinds = {Path(o.path).name for o in outputs}
    assert {"model.pt", "history.json", "pendulum-medium", "pendulum"} <= kinds  # checkpoints, datasets, policies
    assert not any(o.path.endswith("metrics.json") for o in outputs)  # cache: false outputs live in git
    for out in outputs:
        assert (bundle / "files/md5" / out.md5[:2] / out.md5[2:]).is_file(), out
    run(["sha256sum", "--quiet", "-c", "SHA256SUMS"], bundle)
    readme = (bundle / "README.md").read_text()
    for remote in ("dvc remote add -d bundle /path/to/sdmb-smoke", "s3://", "https://", "zenodo", "verify true"):
        assert remote in readme
    run(["sha256sum", "--quiet", "-c", "sdmb-smoke.tar.gz.sha256"], bundle.parent)


def _pull_into_a_fresh_clone(origin: Path, where: Path, url: str) -> Path:
    clone = where / "clone"
    run(["git", "clone", "-q", str(origin), str(clone)], where)
    assert not list(clone.glob("**/model.pt"))  # git alone has none of the artifacts
    run(["dvc", "remote", "add", "-d", "bundle", url], clone)
    run(["dvc", "remote", "modify", "bundle", "verify", "true"], clone)
    run(["dvc", "pull", "-q"], clone)
    status = run(["dvc", "status"], clone)
    assert "up to date" in status.stdout.lower(), status.stdout
    # every pulled artifact passes its own integrity check: the checkpoint loads and evaluates
    run(sdmb("evaluate", "pendulum-medium", "bc", "0"), clone)
    return clone


@pytest.mark.slow  # the smoke pipeline under `dvc repro`
def test_a_fresh_clone_pulls_from_the_unpacked_tarball(origin, bundle, tmp_path):
    with tarfile.open(bundle.parent / "sdmb-smoke.tar.gz") as archive:
        archive.extractall(tmp_path / "download", filter="data")
    _pull_into_a_fresh_clone(origin, tmp_path, str(tmp_path / "download" / "sdmb-smoke"))


@pytest.mark.slow  # the smoke pipeline under `dvc repro`
def test_a_fresh_clone_pulls_from_an_http_server(origin, bundle, tmp_path):
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(bundle))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        _pull_into_a_fresh_clone(origin, tmp_path, f"http://127.0.0.1:{server.server_address[1]}")
    finally:
        server.shutdown()


@pytest.mark.slow  # the smoke pipeline under `dvc repro`
def test_a_corrupted_cache_object_is_not_exported(origin, tmp_path):
    from sdmb.pipeline.artifacts import export_bundle

    model = next(o for o in cached_outputs(origin / "dvc.lock", origin / "dvc.yaml") if o.path.endswith("model.pt"))
    work = tmp_path / "repo"
    shutil.copytree(origin, work)
    obj = work / ".dvc/cache/files/md5" / model.md5[:2] / model.md5[2:]
    os.chmod(obj, 0o644)
    obj.write_bytes(obj.read_bytes()[:-10])
    cwd = Path.cwd()
    os.chdir(work)
    try:
        with pytest.raises(Exception, match="corrupted in the DVC cache"):
            export_bundle(tmp_path / "out", [Output(model.path, model.md5, "train")], "smoke", None)
    finally:
        os.chdir(cwd)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow  # the smoke pipeline under `dvc repro`
def test_artifacts_older_than_their_hash_records_are_checked_against_dvc_lock(origin, tmp_path, monkeypatch):
    """Runs made before history.json / training.json recorded hashes (quick's committed results) fall back to dvc.lock."""
    import json

    from sdmb.data.behaviour import verified_policy
    from sdmb.running.checkpoints import load_run_checkpoint
    from sdmb.core.integrity import CorruptArtifact, note_made

    work = tmp_path / "repo"
    shutil.copytree(origin, work, symlinks=True)
    monkeypatch.chdir(work)
    ckpt = next(p for p in work.glob("**/pendulum-medium/bc/seed0/model.pt") if ".dvc" not in p.parts).parent
    home = next(p for p in work.glob("**/behaviour/pendulum/training.json") if ".dvc" not in p.parts).parent
    for record, key in ((ckpt / "history.json", "checkpoint"), (home / "training.json", "files")):
        data = json.loads(record.read_text())
        del data[key]
        record.unlink()  # DVC may have linked it to the cache: never write through
        record.write_text(json.dumps(data))
        note_made(record)  # the old-format record was made here (a pulled one would be held to dvc.lock's)
    training = json.loads((home / "training.json").read_text())
    load_run_checkpoint(ckpt)  # the file output's md5 in dvc.lock
    assert verified_policy(home, "medium", training) == home / "medium.zip"  # through the folder's .dir listing
    for artifact in (ckpt / "model.pt", home / "medium.zip"):
        data = artifact.read_bytes()
        artifact.unlink()
        artifact.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(CorruptArtifact, match="is not the file that dvc.lock in git records"):
        load_run_checkpoint(ckpt)
    with pytest.raises(CorruptArtifact, match="is not the file that dvc.lock in git records"):
        verified_policy(home, "medium", training)


@pytest.mark.slow  # the smoke pipeline under `dvc repro`
def test_a_profile_outside_git_round_trips_through_its_bundle_into_a_fresh_clone(smoke_made_by_dvc, tmp_path):
    """The README's smoke profile under the committed .gitignore (out/smoke/ ignored): DVC caches every output,
    so the bundle holds the metrics and tables too, and the clone it fills is up to date for both engines."""
    bundle = tmp_path / "sdmb-smoke"
    run_in(["sdmb", "--profile", "smoke", "artifacts", "export", str(bundle)], smoke_made_by_dvc)
    clone = tmp_path / "clone"
    run_in(["git", "clone", "-q", str(smoke_made_by_dvc), str(clone)], tmp_path)
    assert not (clone / "out").exists()
    for cmd in (["dvc", "remote", "add", "-d", "bundle", str(bundle)], ["dvc", "remote", "modify", "bundle", "verify", "true"],
                ["dvc", "pull", "-q"]):
        run_in(cmd, clone)
    assert (clone / "out/smoke/results/metrics/sdmb.json").is_file()
    assert "up to date" in run_in(["dvc", "status"], clone).stdout.lower()
    dry = run_in(["snakemake", "-n", "--config", "profile=smoke"], clone)
    assert "Nothing to be done" in dry.stdout + dry.stderr


# ------------------------------------------------------------------------------------- an import's limits
class _Served(http.server.BaseHTTPRequestHandler):
    """Serves `body` (bytes), `drip` seconds between bytes when set, with a Content-Length unless `undeclared`;
    every response ends within `lifetime` seconds, whatever the client does."""

    body, drip, undeclared, lifetime = b"", 0.0, False, 20.0

    def do_GET(self):
        self.send_response(200)
        if not self.undeclared:
            self.send_header("Content-Length", str(len(self.body)))
        self.end_headers()
        end = time.monotonic() + self.lifetime
        try:
            if not self.drip:
                self.wfile.write(self.body)
                return
            for byte in self.body:
                if time.monotonic() > end:
                    return
                self.wfile.write(bytes([byte]))
                self.wfile.flush()
                time.sleep(self.drip)
        except OSError:  # the client hung up: what a refusal does
            pass

    def log_message(self, *args):
        pass


@contextlib.contextmanager
def serving(**settings) -> Iterator[str]:
    """A local HTTP server on 127.0.0.1 for the block; yields the address of its one file."""
    handler = type("Handler", (_Served,), settings)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/bundle.tar.gz"
    finally:
        server.shutdown()
        server.server_close()


def test_a_download_that_drips_is_refused_within_its_timeout(tmp_path):
    """The reported fault: one byte every 5 s hung `import` with nothing printed (a socket timeout never fires)."""
    from sdmb.pipeline.artifacts import Limits, download

    with serving(body=b"x" * 10_000, drip=0.5) as url:
        started = time.monotonic()
        with pytest.raises(UserError, match=r"less than 64 KiB in 2 s \(--timeout\)"):
            download(url, tmp_path / "download.tar", Limits(timeout=2))
        assert time.monotonic() - started < 2 + 1.5  # the timeout, and a little


@pytest.mark.parametrize("undeclared", [False, True], ids=["declared", "undeclared"])
def test_a_download_past_the_cap_is_refused(tmp_path, undeclared):
    from sdmb.pipeline.artifacts import Limits, download

    target = tmp_path / "download.tar"
    with serving(body=os.urandom(300_000), undeclared=undeclared) as url:
        with pytest.raises(UserError, match=r"--max-bytes"):
            download(url, target, Limits(timeout=10, max_bytes=100_000))
    assert not target.exists() or target.stat().st_size <= 100_000


def test_a_download_within_its_limits_arrives_whole(tmp_path):
    from sdmb.pipeline.artifacts import Limits, download

    body = os.urandom(300_000)
    with serving(body=body) as url:
        download(url, tmp_path / "download.tar", Limits(timeout=10, max_bytes=len(body)))
    assert (tmp_path / "download.tar").read_bytes() == body


def _bomb(path: Path, members: dict[str, int]) -> Path:
    """A .tar.gz of zero-filled members (name -> size): a few KB that unpack to the sum of the sizes."""
    with tarfile.open(path, "w:gz") as archive:
        for name, size in members.items():
            info = tarfile.TarInfo(name)
            info.size = size
            archive.addfile(info, io.BytesIO(bytes(size)))
    return path


@pytest.mark.parametrize("members", [{"bundle/files/md5/00/big": 50 * 2**20},
                                     {f"bundle/files/md5/00/part{i}": 2**20 for i in range(12)}],
                         ids=["one-member", "many-members"])
def test_a_gzip_bomb_is_refused_before_its_expansion_is_written(tmp_path, members):
    from sdmb.pipeline.artifacts import Limits, _stage

    cap = 5 * 2**20
    bomb = _bomb(tmp_path / "bomb.tar.gz", members)
    assert bomb.stat().st_size < 200_000 < sum(members.values())
    staging = tmp_path / "staging"
    staging.mkdir()
    with pytest.raises(UserError, match=r"unpacks to more than 5242880 bytes \(--max-bytes"):
        _stage(str(bomb), staging, Limits(max_bytes=cap))
    assert sum(p.stat().st_size for p in staging.rglob("*") if p.is_file()) <= cap


@pytest.fixture(scope="module")
def dvc_repo(tmp_path_factory) -> Path:
    """A git clone with DVC and a committed dvc.lock recording one checkpoint: what `import` checks against."""
    repo = tmp_path_factory.mktemp("dvc-repo")
    run_in(["git", "init", "-q"], repo)
    run_in(["dvc", "init", "-q"], repo)
    lock = {"schema": "2.0", "stages": {"train": {"cmd": "true", "outs": [
        {"path": "checkpoints/t/bc/seed0/model.pt", "md5": "0123456789abcdef0123456789abcdef", "size": 1}]}}}
    (repo / "dvc.lock").write_text(yaml.safe_dump(lock))
    run_in(["git", "add", "-A"], repo)
    run_in(["git", "-c", "user.name=ci", "-c", "user.email=ci@localhost", "commit", "-qm", "lock"], repo)
    return repo


PROFILE, PATHS = SimpleNamespace(name="x"), SimpleNamespace(data=Path("data"), checkpoints=Path("checkpoints"),
                                                             results=Path("results"), paper=Path("paper"))


@pytest.mark.parametrize("before", [None, b'[\'remote "mine"\']\n    url = /elsewhere\n'], ids=["absent", "present"])
def test_a_failed_remote_import_leaves_the_local_config_as_it_was(dvc_repo, monkeypatch, before):
    """The reported fault: after a failed import of a URL, .dvc/config.local pointed at that URL."""
    from sdmb.pipeline.artifacts import Limits, import_bundle

    monkeypatch.chdir(dvc_repo)
    config = dvc_repo / ".dvc/config.local"
    config.unlink(missing_ok=True)
    if before is not None:
        config.write_bytes(before)
    with serving(body=b"not a bundle") as url:
        with pytest.raises(UserError):
            import_bundle(PROFILE, PATHS, url.removesuffix("/bundle.tar.gz") + "/remote", Limits(timeout=5))
    assert (config.read_bytes() if config.exists() else None) == before
    assert not list((dvc_repo / ".dvc").glob(".sdmb-import-*"))


IMPORT = """
import sys
from sdmb.pipeline.artifacts import Limits, import_bundle
from types import SimpleNamespace
from pathlib import Path
paths = SimpleNamespace(data=Path("data"), checkpoints=Path("checkpoints"), results=Path("results"), paper=Path("paper"))
import_bundle(SimpleNamespace(name="x"), paths, sys.argv[1], Limits(timeout=60))
"""


def test_sigterm_during_an_import_leaves_no_staging_folder(dvc_repo):
    """The reported fault: after SIGTERM an empty `.dvc/.sdmb-import-*` stayed."""
    import subprocess
    import sys

    with serving(body=b"x" * 10_000, drip=0.5) as url:
        process = subprocess.Popen([sys.executable, "-c", IMPORT, url], cwd=dvc_repo, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while not list((dvc_repo / ".dvc").glob(".sdmb-import-*/download.tar")) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert process.poll() is None, process.communicate()[1].decode()
        process.terminate()
        _, err = process.communicate(timeout=30)
    assert "stopped (SIGTERM)" in err.decode()
    assert not list((dvc_repo / ".dvc").glob(".sdmb-import-*"))
