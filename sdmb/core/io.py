"""Files that exist only when complete: write to a temporary name in the same folder, then rename."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

from sdmb.core.errors import UserError

UNWRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it into place only if the block succeeds.

    Works for files and for folders (the block creates whichever it wants at the yielded path).
    A folder that cannot be written (read-only, not the user's) is a UserError naming it.
    """
    path = Path(path)
    with _writable(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    target = tmp / path.name
    try:
        yield target
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        os.replace(target, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_json(path: str | os.PathLike, data: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=_jsonable) + "\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@contextlib.contextmanager
def _writable(path: Path) -> Iterator[None]:
    try:
        yield
    except OSError as error:
        if error.errno not in UNWRITABLE:
            raise
        folder = Path(error.filename or path.parent)
        while not folder.is_dir():  # the folder it could not create, or the temporary name, lies in the one refused
            folder = folder.parent
        raise UserError(f"cannot write {path}: the folder {folder} is not writable ({error.strerror}); "
                        "make it writable or pass another --root.") from None


def read_json(path: str | os.PathLike) -> Any:
    """The JSON in `path`; a file that is not JSON (truncated, edited by hand) is a UserError naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except UnicodeDecodeError:
        reason = "it is not UTF-8 text"
    except json.JSONDecodeError as error:
        reason = f"{error.msg} at line {error.lineno}, column {error.colno}"
    raise UserError(f"{path} is not valid JSON ({reason}): restore it (`dvc pull`, or `git checkout` if "
                    "git tracks it) or remake it with the command that wrote it.")


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars, torch tensors
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def sha256_of(path: str | os.PathLike) -> str:
    """Content hash of a file, or of a folder (its files' relative paths and contents, sorted)."""
    return hashes_of(path)[0]


def hashes_of(path: str | os.PathLike) -> tuple[str, dict[str, str]]:
    """sha256_of(path) and, from the same single read, the sha256 of each file (by relative path)."""
    path = Path(path)
    digest = hashlib.sha256()
    per_file = {}
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        name = file.relative_to(path).as_posix() if path.is_dir() else file.name
        if path.is_dir():
            digest.update(str(file.relative_to(path)).encode())
        own = hashlib.sha256()
        with open(file, "rb") as handle:
            for chunk in iter(lambda: handle.read(1 << 20), b""):
                digest.update(chunk)
                own.update(chunk)
        per_file[name] = own.hexdigest()
    return digest.hexdigest(), per_file
