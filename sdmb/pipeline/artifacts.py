"""`sdmb artifacts export` / `import`: the frozen datasets, behaviour policies and checkpoints as a DVC remote anyone can reach.

A DVC remote on a plain folder has the same layout as the DVC cache (DVC 3: `files/md5/<2 hex>/<30 hex>`,
a folder output as a `.dir` listing plus one object per file), so the bundle is the cache objects of
every output that dvc.lock records, copied with their md5 checked, plus `SHA256SUMS` (for
`sha256sum -c` after a download) and a README with the `sdmb artifacts import` line for each place it
can be published: a folder, a tarball, S3, an HTTP(S) server, Zenodo or a GitHub release.

`import` is the way back in, and trusts nothing the bundle says about itself (a `.sha256` published
beside a tarball is replaced by whoever replaces the tarball): every object is checked against the md5
that dvc.lock, committed to git, records (a folder output through its `.dir` listing, itself checked
against its md5 name) in a private folder beside the DVC cache before it is moved in; a tarball is
read member by member, and anything but plain files and folders inside the bundle is refused.

An import is bounded (`Limits`): a tarball at an HTTP(S) address is streamed here, refused once it stalls
(no 64 KiB for `timeout` seconds, connecting included) or passes its declared size or `max_bytes`; a
tarball is refused once its unpacked bytes would pass `max_bytes`, before they are written; a remote is
given DVC's own connect and read timeouts. A failed import, SIGTERM included (turned into an exception for
its duration), leaves nothing: its staging folder is removed and `.dvc/config.local` restored as it was.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import re
import contextlib
import shutil
import signal
import socket
import subprocess
import tarfile
import tempfile
import threading
import time
import urllib.error
import urllib.request
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from urllib.parse import urlsplit
from pathlib import Path, PurePosixPath

import yaml
from tqdm import tqdm

from sdmb.core.errors import UserError
from sdmb.core.integrity import file_hash
from sdmb.core.io import atomic_path, write_text

OBJECTS = Path("files/md5")  # where DVC 3 keeps md5-addressed objects, in a cache and in a remote alike
OBJECT_NAME = re.compile(r"files/md5/[0-9a-f]{2}/[0-9a-f]{30}(\.dir)?")
SUMS = "SHA256SUMS"
REMOTE = "bundle"  # the name `import` gives a bundle it reads as a DVC remote
TARBALL = (".tar.gz", ".tgz", ".tar")
LOCAL_CONFIG = Path(".dvc/config.local")  # where `import` names a remote bundle; restored when the import fails
PROGRESS = 64 * 1024  # a download that moves fewer bytes than this in `timeout` seconds has stalled


@dataclass(frozen=True)
class Limits:
    """What an import may take: seconds a download may stall, bytes it may download and unpack."""

    timeout: float = 30.0
    max_bytes: int = 64 * 2**30


@dataclass(frozen=True)
class Output:
    """One cached output of dvc.lock: a file, or a folder (md5 ending in `.dir`)."""

    path: str
    md5: str
    stage: str


def cached_outputs(lock: Path = Path("dvc.lock"), dvc_yaml: Path = Path("dvc.yaml"),
                   roots: tuple[Path, ...] = ()) -> list[Output]:
    """The outputs dvc.lock records that DVC caches (not `cache: false`), under `roots` if given."""
    if not lock.exists():
        raise UserError(f"{lock} does not exist: run `dvc repro` (or `dvc commit`) first, so that it records the artifacts.")
    uncached = _uncached(dvc_yaml)
    locked = (yaml.safe_load(lock.read_text()) or {}).get("stages", {})
    outputs = [Output(os.path.normpath(out["path"]), out["md5"], stage) for stage, entry in locked.items()
               for out in entry.get("outs", []) if "md5" in out and os.path.normpath(out["path"]) not in uncached]
    if roots:
        prefixes = [os.path.normpath(r) + "/" for r in roots]
        outputs = [o for o in outputs if any(f"{o.path}/".startswith(prefix) for prefix in prefixes)]
    return outputs


def _uncached(dvc_yaml: Path) -> set[str]:
    if not dvc_yaml.exists():
        return set()
    stages = (yaml.safe_load(dvc_yaml.read_text()) or {}).get("stages", {})
    return {os.path.normpath(path) for stage in stages.values() for kind in ("outs", "metrics", "plots")
            for out in stage.get(kind, []) if isinstance(out, dict)
            for path, options in out.items() if (options or {}).get("cache") is False}


def dvc_cache_dir() -> Path:
    """The repository's DVC cache (honours `dvc cache dir`)."""
    try:
        done = subprocess.run(["dvc", "cache", "dir"], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        done = None
    if done is not None and done.returncode == 0 and done.stdout.strip():
        return Path(done.stdout.strip())
    return Path(".dvc/cache")


def object_path(md5: str) -> Path:
    return OBJECTS / md5[:2] / md5[2:]


def _needed(outputs: list[Output], listing) -> dict[Path, str]:
    """Object (relative to a cache or bundle) -> the path it holds: each output's object and, for a folder
    output, the objects its `.dir` listing names; `listing(relative, path)` gives the listing's file once checked."""
    needed: dict[Path, str] = {}
    for out in outputs:
        needed[object_path(out.md5)] = out.path
        if out.md5.endswith(".dir"):
            for entry in json.loads(listing(object_path(out.md5), out.path).read_text()):
                needed[object_path(entry["md5"])] = f"{out.path}/{entry['relpath']}"
    return needed


def objects_of(outputs: list[Output], cache: Path) -> list[Path]:
    """Every object (relative to the cache) the outputs need: files, and folders' listings plus their files."""
    needed = _needed(outputs, lambda relative, path: _cached(cache, relative, path))
    for relative, path in needed.items():
        _cached(cache, relative, path)
    return sorted(needed)


def _cached(cache: Path, relative: Path, path: str) -> Path:
    found = Path(cache) / relative
    if not found.is_file():
        raise UserError(f"{path} is not in the DVC cache ({found} is missing): run `dvc pull` or `dvc commit` first.")
    return found


def export_bundle(dest: Path, outputs: list[Output], profile: str, commit: str | None, tar: bool = False) -> dict:
    """Write the bundle folder `dest` (and `dest`.tar.gz with its .sha256 if `tar`); return a summary."""
    dest = Path(dest)
    cache = dvc_cache_dir()
    objects = objects_of(outputs, cache)
    sums = []
    with atomic_path(dest) as tmp:
        for relative in tqdm(objects, desc="export", unit="object", mininterval=2):
            sums.append(f"{_copy_checked(cache / relative, tmp / relative)}  {relative.as_posix()}")
        (tmp / SUMS).write_text("\n".join(sums) + "\n")
        size = sum((tmp / r).stat().st_size for r in objects)
        summary = {"profile": profile, "commit": commit, "outputs": len(outputs), "objects": len(objects),
                   "bytes": size, "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")}
        (tmp / "README.md").write_text(bundle_readme(dest.name, summary, outputs))
    if tar:
        tarball = dest.with_name(dest.name + ".tar.gz")
        with atomic_path(tarball) as tmp:
            with tarfile.open(tmp, "w:gz") as archive:
                archive.add(dest, arcname=dest.name)
            digest = file_hash(tmp)
        write_text(tarball.with_name(tarball.name + ".sha256"), f"{digest}  {tarball.name}\n")
        summary["tarball"] = str(tarball)
    return summary


def _copy_checked(source: Path, target: Path) -> str:
    """Copy one object, checking it against its md5 name; return its sha256."""
    target.parent.mkdir(parents=True, exist_ok=True)
    md5, sha = hashlib.md5(), hashlib.sha256()
    with open(source, "rb") as src, open(target, "wb") as dst:
        for chunk in iter(lambda: src.read(1 << 20), b""):
            md5.update(chunk)
            sha.update(chunk)
            dst.write(chunk)
    expected = source.parent.name + source.name.removesuffix(".dir")
    if md5.hexdigest() != expected:
        raise UserError(f"{source} is corrupted in the DVC cache (its md5 is not its name): run `dvc pull` or "
                        "`dvc repro` to restore it, then export again.")
    return sha.hexdigest()


def bundle_readme(name: str, summary: dict, outputs: list[Output]) -> str:
    listing = "\n".join(f"    {o.path}" for o in outputs)
    size = f"{summary['bytes'] / 1e6:.1f} MB"
    return f"""# sdmb-bench artifacts: profile `{summary['profile']}`

A DVC remote as a folder: {summary['objects']} objects ({size}) for the {summary['outputs']} outputs that
dvc.lock records at commit `{summary['commit']}`:

{listing}

`{SUMS}` holds the sha256 of every object (`sha256sum -c {SUMS}` inside this folder): a check for
transfer errors only. The defence is dvc.lock, which git holds: in a clone of the repository at that
commit, import the bundle, which checks every object against the md5 dvc.lock records before it
enters the DVC cache, refuses tarball members that are links or escape the bundle, and checks the
artifacts out:

    sdmb --profile {summary['profile']} artifacts import /path/to/{name}          # this folder (a disk, a share)
    sdmb --profile {summary['profile']} artifacts import {name}.tar.gz            # the tarball, downloaded
    sdmb --profile {summary['profile']} artifacts import https://zenodo.org/records/RECORD/files/{name}.tar.gz
    sdmb --profile {summary['profile']} artifacts import s3://BUCKET/sdmb-bench   # a remote (pip install "dvc[s3]")
    sdmb --profile {summary['profile']} artifacts import https://HOST/PATH/{name} # any HTTP(S) server serving this folder
    dvc status        # "Data and pipelines are up to date."

Or as a plain DVC remote, always with `verify true`, so that `dvc pull` re-hashes every object
against the md5 dvc.lock records (then `sdmb` checks each file against the hash recorded beside it
before reading it):

    dvc remote add -d bundle /path/to/{name}        # or s3://BUCKET/sdmb-bench, https://HOST/PATH/{name}
    dvc remote modify bundle verify true
    dvc pull

Made by `sdmb --profile {summary['profile']} artifacts export`, {summary['created']}.
"""


def profile_outputs(profile, paths) -> list[Output]:
    """Every cached output dvc.lock records under the profile's artifact folders."""
    roots = (paths.data, paths.checkpoints, paths.results, paths.paper)  # behaviour policies are under data
    outputs = cached_outputs(roots=roots)
    if not outputs:
        raise UserError(f"dvc.lock records no cached output under {', '.join(map(str, roots))} for profile "
                        f"'{profile.name}': run `sdmb --profile {profile.name} dvc-yaml` and `dvc repro` first.")
    return outputs


def export(params: dict, profile, paths, dest: Path, tar: bool = False) -> dict:
    """`sdmb artifacts export`: every cached output under the profile's artifact folders."""
    from sdmb.reports.manifest import git_state

    outputs = profile_outputs(profile, paths)
    dest = Path(dest)
    if dest.exists() and any(dest.iterdir()):
        raise UserError(f"{dest} exists and is not empty: choose a new folder for the bundle.")
    return export_bundle(dest, outputs, profile.name, git_state(Path.cwd())["commit"], tar=tar)


# ------------------------------------------------------------------------------------------ import
def import_bundle(profile, paths, source: str, limits: Limits = Limits()) -> dict:
    """`sdmb artifacts import`: the profile's objects from a bundle into the DVC cache, checked, then checked out."""
    _check_lock_is_committed()
    outputs = profile_outputs(profile, paths)
    cache = dvc_cache_dir()
    with _terminate_raises():
        if "://" in source and not source.endswith(TARBALL):
            with _config_restored_on_failure(LOCAL_CONFIG):
                _fetch_remote(source, outputs, cache, limits)
            moved = None
        else:
            cache.parent.mkdir(parents=True, exist_ok=True)
            staging = Path(tempfile.mkdtemp(prefix=".sdmb-import-", dir=cache.parent))  # same file system: moves are renames
            try:
                bundle = _stage(source, staging, limits)
                moved = _move_into(cache, bundle, verified_objects(bundle, outputs, source))
            finally:
                shutil.rmtree(staging, ignore_errors=True)
        _dvc("checkout", *(o.path for o in outputs))
    return {"outputs": len(outputs), "moved": moved, "remote": REMOTE if moved is None else None}


def _fetch_remote(source: str, outputs: list[Output], cache: Path, limits: Limits) -> None:
    _dvc("remote", "add", "--local", "--force", "--default", REMOTE, source)
    _dvc("remote", "modify", "--local", REMOTE, "verify", "true")  # DVC re-hashes every object it downloads
    if urlsplit(source).scheme in ("http", "https"):
        for option in ("connect_timeout", "read_timeout"):
            _dvc("remote", "modify", "--local", REMOTE, option, str(int(max(1, limits.timeout))))
    _dvc("fetch", "--remote", REMOTE, *(o.path for o in outputs))  # quiet about objects the remote lacks
    try:
        objects_of(outputs, cache)
    except UserError as missing:
        raise UserError(f"{source} did not supply every object dvc.lock records (`dvc fetch` left some out of the "
                        "DVC cache): check the bundle's address, or export the bundle again at this commit.") from missing


@contextlib.contextmanager
def _config_restored_on_failure(config: Path) -> Iterator[None]:
    """`config` as it was (or absent, as it was) when the block fails."""
    before = config.read_bytes() if config.is_file() else None
    try:
        yield
    except BaseException:
        if before is None:
            config.unlink(missing_ok=True)
        else:
            with atomic_path(config) as tmp:
                tmp.write_bytes(before)
        raise


@contextlib.contextmanager
def _terminate_raises() -> Iterator[None]:
    """SIGTERM as an exception while the block runs, so that its cleanups run (the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def terminated(signum, frame):
        raise UserError("the import was stopped (SIGTERM) before it finished; run it again to complete it.")

    previous = signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _check_lock_is_committed() -> None:
    """The trust root is dvc.lock as git holds it, not as the working tree may have been edited."""
    committed = subprocess.run(["git", "cat-file", "-e", "HEAD:dvc.lock"], capture_output=True)
    changed = subprocess.run(["git", "status", "--porcelain", "--", "dvc.lock"], capture_output=True, text=True)
    if committed.returncode or changed.returncode or changed.stdout.strip():
        raise UserError("dvc.lock differs from the commit (or this is not a git clone), and a bundle is checked against "
                        "the committed one: run `git checkout dvc.lock` in a clone of the repository, then import again.")


def _dvc(*args: str) -> None:
    done = subprocess.run(["dvc", *args], capture_output=True, text=True)
    if done.returncode:
        lines = (done.stderr + done.stdout).strip().splitlines() or ["no output"]
        last = next((line for line in reversed(lines) if line.startswith("ERROR")), lines[-1])
        raise UserError(f"`dvc {' '.join(args[:2])}` failed ({last}): check the bundle's address and run it again.")


def _stage(source: str, staging: Path, limits: Limits = Limits()) -> Path:
    """A private copy of the bundle in `staging` (downloaded, unpacked or copied); return the folder holding SHA256SUMS."""
    if "://" in source:  # a tarball at a URL (a Zenodo record, a GitHub release)
        if urlsplit(source).scheme in ("http", "https"):
            download(source, staging / "download.tar", limits)
        else:  # another scheme DVC can read (s3://, gs://, ...), its own timeouts
            _dvc("get-url", source, str(staging / "download.tar"))
        _extract(staging / "download.tar", staging / "bundle", source, limits)
    elif Path(source).is_dir():
        _copy_folder(Path(source), staging / "bundle")
    elif Path(source).is_file():
        _extract(Path(source), staging / "bundle", source, limits)
    else:
        raise UserError(f"{source} does not exist: give a bundle folder, its tarball, or a URL (see docs/ARTIFACTS.md).")
    found = sorted(staging.glob(f"bundle/{SUMS}")) + sorted(staging.glob(f"bundle/*/{SUMS}"))
    if len(found) != 1:
        raise UserError(f"{source} holds no single {SUMS}, so it is not a bundle made by `sdmb artifacts export`: "
                        "check that you downloaded the right file.")
    return found[0].parent


class _HttpOnly(urllib.request.HTTPRedirectHandler):
    """Redirects to HTTP(S) only (urllib's default also follows ftp://), at most urllib's 10 hops, loops refused."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        if urlsplit(newurl).scheme not in ("http", "https"):
            raise urllib.error.HTTPError(newurl, code, f"redirect to {urlsplit(newurl).scheme}: is refused", headers, fp)
        return super().redirect_request(req, fp, code, msg, headers, newurl)


def download(url: str, target: Path, limits: Limits = Limits()) -> None:
    """Stream `url` into `target`, refused once it stalls (fewer than PROGRESS bytes in `limits.timeout` seconds)
    or passes its declared size or `limits.max_bytes`."""
    def refused(why: str) -> UserError:
        return UserError(f"{url} is refused: {why}: check the address, or download the bundle by hand and import the file.")

    try:
        with urllib.request.build_opener(_HttpOnly).open(url, timeout=limits.timeout) as response:
            declared = response.headers.get("Content-Length")
            declared = int(declared) if declared and declared.isdigit() else None
            if declared is not None and declared > limits.max_bytes:
                raise refused(f"it declares {declared} bytes, more than the {limits.max_bytes} allowed (--max-bytes)")
            cap = min(limits.max_bytes, declared) if declared is not None else limits.max_bytes
            received, since, mark = 0, time.monotonic(), 0
            with open(target, "xb") as out:
                while True:
                    left = limits.timeout - (time.monotonic() - since)
                    if left <= 0:
                        raise socket.timeout
                    _read_timeout(response, left)
                    chunk = response.read1(PROGRESS)
                    if not chunk:
                        break
                    received += len(chunk)
                    if received > cap:
                        raise refused(f"it sends more than {'its declared' if cap == declared else 'the allowed'} "
                                      f"{cap} bytes (--max-bytes)")
                    out.write(chunk)
                    if received - mark >= PROGRESS:
                        since, mark = time.monotonic(), received
            if declared is not None and received != declared:
                raise refused(f"it ended after {received} of its declared {declared} bytes")
    except (socket.timeout, TimeoutError):
        raise refused(f"it sent less than {PROGRESS // 1024} KiB in {limits.timeout:g} s (--timeout)") from None
    except (urllib.error.URLError, OSError, ValueError) as error:
        raise refused(f"{type(error).__name__}: {getattr(error, 'reason', error)}") from None


def _read_timeout(response, seconds: float) -> None:
    """The socket's timeout for the next read: what is left of the stall allowance (http.client keeps the socket
    as `fp.raw._sock`; where it does not, each read waits at most the whole allowance)."""
    sock = getattr(getattr(getattr(response, "fp", None), "raw", None), "_sock", None)
    if sock is not None:
        sock.settimeout(max(seconds, 0.01))


def _extract(tarball: Path, into: Path, source: str, limits: Limits = Limits()) -> None:
    """Unpack plain files and folders only, each checked to land inside `into` (tarfile's own filter is not relied on),
    refused before the unpacked bytes would pass `limits.max_bytes`."""
    seen, unpacked = set(), 0
    try:
        with tarfile.open(tarball, "r:*") as archive:
            for member in archive:
                name = _member_path(member, source)
                if name is None:
                    continue
                if name in seen:
                    raise UserError(f"{source} is refused: its member '{member.name}' appears twice: download it again from its publisher.")
                seen.add(name)
                target = into / name
                if member.isdir():
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                if unpacked + member.size > limits.max_bytes:
                    raise UserError(f"{source} is refused: it unpacks to more than {limits.max_bytes} bytes (--max-bytes; "
                                    f"at '{member.name}'): check that it is the bundle, or raise --max-bytes.")
                target.parent.mkdir(parents=True, exist_ok=True)
                with archive.extractfile(member) as src, open(target, "xb") as dst:
                    for chunk in iter(lambda: src.read(1 << 20), b""):
                        unpacked += len(chunk)
                        if unpacked > limits.max_bytes:  # not trusting the header's size
                            raise UserError(f"{source} is refused: it unpacks to more than {limits.max_bytes} bytes "
                                            "(--max-bytes): check that it is the bundle, or raise --max-bytes.")
                        dst.write(chunk)
    except (tarfile.TarError, EOFError, OSError, zlib.error) as error:
        raise UserError(f"{source} is not a readable tarball ({type(error).__name__}: {error}), e.g. truncated in the "
                        "download: download it again.") from error


def _member_path(member: tarfile.TarInfo, source: str) -> PurePosixPath | None:
    """The member's path inside the bundle, or a UserError for one that escapes it or is not a plain file or folder."""
    kind = next((k for test, k in ((member.issym, "a symbolic link"), (member.islnk, "a hard link"),
                                   (member.isdev, "a device or FIFO")) if test()), None)
    if kind is None and not (member.isfile() or member.isdir()):
        kind = "neither a file nor a folder"
    if kind:
        raise UserError(f"{source} is refused: its member '{member.name}' is {kind}, and a bundle holds only plain files "
                        "and folders: download it again from its publisher or ask them to re-export it.")
    path = PurePosixPath(member.name)
    if path.is_absolute() or ".." in path.parts or "\\" in member.name or "\0" in member.name:
        raise UserError(f"{source} is refused: its member '{member.name}' would land outside the bundle: download it "
                        "again from its publisher or ask them to re-export it.")
    parts = [part for part in path.parts if part != "."]
    return PurePosixPath(*parts) if parts else None


def _copy_folder(folder: Path, into: Path) -> None:
    """Copy a bundle folder's plain files; a link or special file in it is refused, as in a tarball."""
    for top, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = Path(top) / name
            if path.is_symlink() or not (path.is_dir() or path.is_file()):
                raise UserError(f"{folder} is refused: {path} is a link or a special file, and a bundle holds only plain "
                                "files and folders: copy the bundle again from its publisher.")
            if path.is_file():
                (into / path.relative_to(folder)).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, into / path.relative_to(folder))


def verified_objects(bundle: Path, outputs: list[Output], source: str) -> list[Path]:
    """The objects (relative to `bundle`) the outputs need, each matching SHA256SUMS and the md5 that dvc.lock records."""
    sums = _read_sums(bundle, source)
    for relative, sha in sums.items():
        if file_hash(bundle / relative) != sha:
            raise UserError(f"{bundle.name}/{relative} in {source} does not match its line in {SUMS} (corrupted in "
                            "transfer): download the bundle again.")
    def checked(relative: Path, path: str) -> Path:
        _check_object(bundle, relative, path, sums, source)
        return bundle / relative

    needed = _needed(outputs, checked)  # a folder's listing is checked before it is read
    for relative, path in needed.items():
        checked(relative, path)
    return sorted(needed)


def _read_sums(bundle: Path, source: str) -> dict[Path, str]:
    sums = {}
    for line in (bundle / SUMS).read_text().splitlines():
        sha, _, name = line.partition("  ")
        if not (re.fullmatch(r"[0-9a-f]{64}", sha) and OBJECT_NAME.fullmatch(name) and (bundle / name).is_file()):
            raise UserError(f"{source} is refused: its {SUMS} line '{line[:120]}' does not name an object of the bundle: "
                            "download it again from its publisher or ask them to re-export it.")
        sums[Path(name)] = sha
    return sums


def _check_object(bundle: Path, relative: Path, path: str, sums: dict[Path, str], source: str) -> None:
    """`relative` must be listed in SHA256SUMS and hash to its md5 name, which dvc.lock (from git) chose."""
    if relative not in sums:
        raise UserError(f"{source} has no object for {path} ({relative}), so it was exported at another commit: export "
                        "the bundle again at this commit, or check out the commit it was made from.")
    if file_hash(bundle / relative, "md5") != relative.parent.name + relative.name.removesuffix(".dir"):
        raise UserError(f"{relative} in {source} does not match the md5 that dvc.lock records for {path} (the bundle "
                        "was altered or made from other files): nothing was imported; get the bundle again from its publisher.")


def _move_into(cache: Path, bundle: Path, objects: list[Path]) -> int:
    """Rename the verified objects into the cache (read-only, as DVC keeps them); return how many were new."""
    moved = 0
    for relative in objects:
        target = cache / relative
        if target.is_file():
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        os.chmod(bundle / relative, 0o444)
        os.replace(bundle / relative, target)
        moved += 1
    return moved
