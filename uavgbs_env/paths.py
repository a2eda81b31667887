"""Output paths: checked before the long computation, written atomically, never through a link.

Every command that writes a file or a folder calls :func:`check_output_file`,
:func:`check_output_dir` or :func:`check_output_files` on it *before* it starts working, so a
bad path costs one line (:class:`~uavgbs_env.errors.OutputPathError`, exit status 2) instead
of a traceback after minutes of computation. Files are then written with :func:`atomic_write`
(a temporary file created in the target folder, moved into place with ``os.replace``), so an
interrupted write never leaves a half-written file behind, and a link planted where an output
goes is never written through: a target that is a symbolic link (dangling or not), a folder,
or a file that cannot be replaced is refused, before the work and again at the write.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from .errors import OutputPathError

_UMASK = os.umask(0)
os.umask(_UMASK)
NAME_MAX = 255  # bytes of one path component (Linux, macOS, Windows)


def quote(path: str | os.PathLike) -> str:
    """A path as it appears in an error message: one line whatever it holds (``repr`` of a
    name with a newline, a control character or a quote; the plain name otherwise)."""
    s = os.fspath(path)
    s = s if isinstance(s, str) else os.fsdecode(s)
    return repr(s) if (not s.isprintable() or "'" in s or '"' in s) else s


def check_name_length(path: str | os.PathLike, what: str) -> None:
    """A path component over :data:`NAME_MAX` bytes is refused in one line (the OS would
    answer ``ENAMETOOLONG`` somewhere deep in the work)."""
    for part in Path(path).parts:
        if len(os.fsencode(part)) > NAME_MAX:
            raise OutputPathError(f"{what} {quote(_short(path))}: a name in the path is longer than "
                                  f"{NAME_MAX} bytes")


def _short(path: str | os.PathLike, keep: int = 60) -> str:
    s = os.fspath(path)
    s = s if isinstance(s, str) else os.fsdecode(s)
    return s if len(s) <= 2 * keep else f"{s[:keep]}...{s[-keep:]}"


def _nearest_existing(p: Path) -> Path:
    q = p
    while not os.path.lexists(q) and q != q.parent:
        q = q.parent
    return q


def _check_parent(p: Path, what: str) -> None:
    parent = p.parent if str(p.parent) else Path(".")
    anc = _nearest_existing(parent)
    if os.path.lexists(anc) and not anc.is_dir():
        raise OutputPathError(f"{what} {quote(p)}: cannot write under {quote(anc)}: it is "
                              f"{'a dangling link' if anc.is_symlink() else 'a file'}, not a folder")
    if anc.exists() and not os.access(anc, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what} {quote(p)}: folder {quote(anc)} is not writable")


def _check_target(p: Path, what: str) -> None:
    """``p`` itself: absent, or a plain file that can be replaced (never a link or a folder)."""
    if p.is_symlink():
        raise OutputPathError(f"{what} {quote(p)}: is a symbolic link"
                              f"{' (dangling)' if not p.exists() else ''}; refusing to write through it "
                              f"(remove it or choose another name)")
    if p.is_dir():
        raise OutputPathError(f"{what} {quote(p)}: is a folder, expected a file name")
    if p.exists() and not p.is_file():
        raise OutputPathError(f"{what} {quote(p)}: exists and is not a regular file")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{what} {quote(p)}: the file exists and is read-only")


def check_output_file(path: str | os.PathLike, what: str = "output", suffix: str | None = None) -> Path:
    """Check that ``path`` can be written as a file (its folders are created later as
    needed). ``suffix``: the extension the writer appends when missing (e.g. ``.png``);
    the returned path is the one that will really be written. ``what`` names the option
    in the message (e.g. ``--plot``). A name ending in ``/`` names a folder: refused."""
    s = os.fspath(path)
    check_name_length(s, what)
    if not str(s) or str(s).endswith(("/", os.sep)) or Path(s).name in ("", ".", ".."):
        raise OutputPathError(f"{what} {quote(s)}: names a folder, expected a file name")
    p = Path(s)
    if p.is_dir():  # (before the suffix: --plot DIR must not quietly write DIR.png)
        raise OutputPathError(f"{what} {quote(p)}: is a folder, expected a file name")
    if suffix and p.suffix.lower() != suffix.lower():
        p = p.with_name(p.name + suffix)
        check_name_length(p, what)
    _check_target(p, what)
    _check_parent(p, what)
    return p


def check_output_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Check that ``path`` is (or can be created as) a writable folder."""
    check_name_length(path, what)
    p = Path(path)
    if p.is_symlink() and not p.exists():
        raise OutputPathError(f"{what} {quote(p)}: is a dangling symbolic link, expected a folder")
    if os.path.lexists(p) and not p.is_dir():
        raise OutputPathError(f"{what} {quote(p)}: is a file, expected a folder")
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise OutputPathError(f"{what} {quote(p)}: the folder is not writable")
        return p
    _check_parent(p, what)
    return p


def check_output_files(folder: str | os.PathLike, names: Iterable[str], what: str = "--out") -> Path:
    """:func:`check_output_dir` on ``folder`` and :func:`check_output_file`'s target check on
    every file the command will write there (a link, a folder or a read-only file planted
    under one of those names is refused before any work)."""
    p = check_output_dir(folder, what)
    for name in names:
        _check_target(p / name, what)
    return p


def make_output_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """:func:`check_output_dir`, then create it (and its parents)."""
    p = check_output_dir(path, what)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{what} {quote(p)}: cannot create the folder ({exc.strerror or exc})") from None
    return p


@contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", what: str = "output", **open_kw) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success move it to ``path`` (``os.replace``,
    which replaces a name and never follows a link), on any error remove it, so ``path`` is
    either the old file or the complete new one. A target that is a link or a folder is
    refused (:class:`~uavgbs_env.errors.OutputPathError`)."""
    p = Path(path)
    if "b" not in mode:
        open_kw.setdefault("encoding", "utf-8")
    check_name_length(p, what)
    _check_target(p, what)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name[:200]}.", suffix=".tmp", dir=str(p.parent))
    except OSError as exc:
        raise OutputPathError(f"{what} {quote(p)}: cannot write ({exc.strerror or exc})") from None
    ok = False
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; keep the usual permissions
        with os.fdopen(fd, mode, **open_kw) as fh:
            yield fh
        _check_target(p, what)  # planted while we computed: still never written through
        os.replace(tmp, p)
        ok = True
    except IsADirectoryError:
        raise OutputPathError(f"{what} {quote(p)}: is a folder, expected a file name") from None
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


def atomic_savefig(fig, path: str | os.PathLike, dpi: int = 110, what: str = "output", fmt: str | None = None) -> Path:
    """A matplotlib figure (anything with ``savefig``) rendered in memory, then written with
    :func:`atomic_write_bytes`; the format is the extension's unless ``fmt`` names one."""
    import io

    p = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format=fmt or (p.suffix[1:].lower() or "png"))
    atomic_write_bytes(p, buf.getvalue(), what)
    return p
