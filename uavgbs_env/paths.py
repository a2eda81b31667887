"""Output paths: checked before the long computation, written atomically.

Every command that writes a file or a folder calls :func:`check_output_file` or
:func:`check_output_dir` on it *before* it starts working, so a bad path costs one line
(:class:`~uavgbs_env.errors.OutputPathError`, exit status 2) instead of a traceback after
minutes of computation; files are then written with :func:`atomic_write` (a temporary
file beside the target, moved into place with ``os.replace``), so an interrupted write
never leaves a half-written file behind.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from .errors import OutputPathError

_UMASK = os.umask(0)
os.umask(_UMASK)


def _nearest_existing(p: Path) -> Path:
    q = p
    while not q.exists() and q != q.parent:
        q = q.parent
    return q


def _check_parent(p: Path, what: str) -> None:
    parent = p.parent if str(p.parent) else Path(".")
    anc = _nearest_existing(parent)
    if anc.exists() and not anc.is_dir():
        raise OutputPathError(f"{what} {p}: cannot write under {anc}: it is a file, not a folder")
    if anc.exists() and not os.access(anc, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what} {p}: folder {anc} is not writable")


def check_output_file(path: str | os.PathLike, what: str = "output", suffix: str | None = None) -> Path:
    """Check that ``path`` can be written as a file (its folders are created later as
    needed). ``suffix``: the extension the writer appends when missing (e.g. ``.png``);
    the returned path is the one that will really be written. ``what`` names the option
    in the message (e.g. ``--plot``)."""
    p = Path(path)
    if str(path).endswith(("/", os.sep)) or p.is_dir():
        raise OutputPathError(f"{what} {path}: is a folder, expected a file name")
    if suffix and p.suffix.lower() != suffix.lower():
        p = p.with_name(p.name + suffix)
        if p.is_dir():
            raise OutputPathError(f"{what} {p}: is a folder, expected a file name")
    _check_parent(p, what)
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{what} {p}: the file exists and is read-only")
    return p


def check_output_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Check that ``path`` is (or can be created as) a writable folder."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputPathError(f"{what} {p}: is a file, expected a folder")
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise OutputPathError(f"{what} {p}: the folder is not writable")
        return p
    _check_parent(p, what)
    return p


def make_output_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """:func:`check_output_dir`, then create it (and its parents)."""
    p = check_output_dir(path, what)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{what} {p}: cannot create the folder ({exc.strerror or exc})") from None
    return p


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", what: str = "output", **open_kw) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success move it to ``path`` (``os.replace``),
    on any error remove it, so ``path`` is either the old file or the complete new one."""
    p = Path(path)
    if "b" not in mode:
        open_kw.setdefault("encoding", "utf-8")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=str(p.parent))
    except OSError as exc:
        raise OutputPathError(f"{what} {p}: cannot write ({exc.strerror or exc})") from None
    ok = False
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; keep the usual permissions
        with os.fdopen(fd, mode, **open_kw) as fh:
            yield fh
        os.replace(tmp, p)
        ok = True
    except IsADirectoryError:
        raise OutputPathError(f"{what} {p}: is a folder, expected a file name") from None
    finally:
        if not ok:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def atomic_write_text(path: str | os.PathLike, text: str, what: str = "output") -> None:
    with atomic_write(path, "w", what=what) as fh:
        fh.write(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, what: str = "output") -> None:
    with atomic_write(path, "wb", what=what) as fh:
        fh.write(data)
