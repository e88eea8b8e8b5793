"""The export / pull round trip, for real: a smoke pipeline under `dvc repro` in a scratch git repository,
`sdmb artifacts export`, then fresh clones that `dvc pull` from the bundle (an unpacked tarball, and
an HTTP server) and are up to date, with every artifact passing its integrity check."""

from __future__ import annotations

import functools
import http.server
import os
import shutil
import tarfile
import threading
from pathlib import Path

import pytest

from sdmb.pipeline.artifacts import Output, cached_outputs
from smoke_repo import run, run_in, sdmb

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def origin(smoke_origin) -> Path:
    return smoke_origin


@pytest.fixture(scope="module")
def bundle(smoke_bundle) -> Path:
    return smoke_bundle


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


def test_a_fresh_clone_pulls_from_the_unpacked_tarball(origin, bundle, tmp_path):
    with tarfile.open(bundle.parent / "sdmb-smoke.tar.gz") as archive:
        archive.extractall(tmp_path / "download", filter="data")
    _pull_into_a_fresh_clone(origin, tmp_path, str(tmp_path / "download" / "sdmb-smoke"))


def test_a_fresh_clone_pulls_from_an_http_server(origin, bundle, tmp_path):
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(bundle))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        _pull_into_a_fresh_clone(origin, tmp_path, f"http://127.0.0.1:{server.server_address[1]}")
    finally:
        server.shutdown()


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
