"""Atomic output sets: every command writes its files as one set, or not at all.

A command writes into a private temporary directory beside its target
folder; on success the files are moved in (with SIGINT/SIGTERM/SIGHUP held
back while the renames run, so an interrupt cannot leave a mixed set), the
files this command wrote last time but not now are removed, and the
manifest ``DIR/.casadical-outputs`` is rewritten.  On an exception, or after
:meth:`OutputSet.discard`, nothing in the target changes and the temporary
directory is removed.  Only files listed in the manifest are ever replaced
or removed; a lock beside the target refuses a concurrent run into it.

Nothing outside the target is ever touched: a manifest entry that is not a
plain relative name inside the set (``../x``, ``/abs``, ``a/./b``) is
refused, naming the manifest and the entry (:func:`read_manifest`), and a
folder inside the set that is a symbolic link or a file is refused, never
written through (every component is checked, and the renames and removals
go through folder descriptors opened with ``O_NOFOLLOW``).  Inputs are read
with :func:`read_input_bytes` (regular files of sane size only).

Typical use::

    with OutputSet(out, command="calibrate", inputs=[model_path, data_path]) as o:
        o.write_csv("summary.csv", df, index=False)
        fig.savefig(o.path("figure.png"))

Batch commands call :meth:`OutputSet.checkpoint` after each finished run to
commit what is done so far (an interrupted batch keeps it).  Single files
(``fk --out``, ``design --out``) use :func:`atomic_file`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Literal

from .signals import checkpoint, held

#: above this many calibration poses ``--residuals`` defaults to ``summary`` (residuals_summary.csv)
RESIDUALS_ALL_MAX = 100_000

__all__ = [
    "OutputError",
    "OutputSet",
    "atomic_file",
    "atomic_write_text",
    "atomic_write_csv",
    "check_input_file",
    "read_input_bytes",
    "input_sha256",
    "read_manifest",
    "preflight",
    "MANIFEST",
    "MAX_TEXT_BYTES",
    "MAX_DATA_BYTES",
]

#: name of the manifest inside an output folder (JSON: file name → command that wrote it)
MANIFEST = ".casadical-outputs"
_TMP_PREFIX = ".casadical-tmp-"
_LOCK_PREFIX = ".casadical-lock-"


class OutputError(Exception):
    """An output target that cannot be written safely (the message says why and what to do)."""


#: largest input read whole into memory: model files, configs, manifests, parameter tables, URDFs
MAX_TEXT_BYTES = 64 << 20
#: largest measurement file (the fast reader streams it; the careful CSV reader holds it in memory)
MAX_DATA_BYTES = 8 << 30


def _mib(n: int) -> str:
    return f"{n / (1 << 20):.0f} MiB" if n < (1 << 30) else f"{n / (1 << 30):.0f} GiB"


def _check_stat(p: Path, st: os.stat_result, what: str, max_bytes: int | None) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"{p}: is a directory, expected a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{p}: is not a regular file (a FIFO, socket or device); give a regular {what}")
    if max_bytes is not None and st.st_size > max_bytes:
        raise ValueError(
            f"{p}: {st.st_size} bytes is too large for a {what} (limit {_mib(max_bytes)}); "
            "check that this is the right file"
        )


def check_input_file(path: str | os.PathLike, what: str = "file", max_bytes: int | None = MAX_DATA_BYTES) -> Path:
    """Return ``Path(path)`` if it names an existing regular file (after symlinks) of sane size, else raise.

    FIFOs, devices and directories are refused before anything opens them
    (a FIFO would block forever, ``/dev/zero`` never ends), and so is a file
    larger than ``max_bytes`` (None: no limit).  Raises
    :class:`FileNotFoundError` for a missing file and :class:`ValueError`
    otherwise, each naming the file.  :func:`read_input_bytes` reads it.
    """
    p = Path(path)
    if str(path) == "":
        raise ValueError(f"empty {what} name")
    try:
        st = p.stat()
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: {what} not found") from None
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the name
        raise ValueError(f"{p}: cannot read the {what}: {getattr(exc, 'strerror', None) or exc}") from None
    _check_stat(p, st, what, max_bytes)
    return p


@contextlib.contextmanager
def _open_input(path, what: str, max_bytes: int | None) -> Iterator[tuple[Path, int]]:
    """A blocking descriptor of the checked regular file ``path`` (opened non-blocking, checked by ``fstat``)."""
    p = check_input_file(path, what, max_bytes)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags)
    except FileNotFoundError:
        raise FileNotFoundError(f"{p}: {what} not found") from None
    except OSError as exc:
        raise ValueError(f"{p}: cannot read the {what}: {exc.strerror or exc}") from None
    try:
        _check_stat(p, os.fstat(fd), what, max_bytes)  # a FIFO or device swapped in after the check
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        yield p, fd
    finally:
        os.close(fd)


def _chunks(p: Path, fd: int, what: str, max_bytes: int | None) -> Iterator[bytes]:
    total = 0
    try:
        while b := os.read(fd, 1 << 20):
            total += len(b)
            if max_bytes is not None and total > max_bytes:  # it grew while read
                raise ValueError(
                    f"{p}: more than {_mib(max_bytes)} is too large for a {what}; check that this is the right file"
                )
            yield b
    except OSError as exc:
        raise ValueError(f"{p}: cannot read the {what}: {exc.strerror or exc}") from None


def read_input_bytes(path: str | os.PathLike, what: str = "file", max_bytes: int | None = MAX_DATA_BYTES) -> bytes:
    """The bytes of the regular input file ``path``, checked as :func:`check_input_file` checks it.

    The file is opened without blocking and checked on the open descriptor
    (``fstat``), so a FIFO or device swapped in after a check is refused too,
    never read; at most ``max_bytes`` are read.  Raises as :func:`check_input_file`.
    """
    with _open_input(path, what, max_bytes) as (p, fd):
        return b"".join(_chunks(p, fd, what, max_bytes))


def input_sha256(path: str | os.PathLike, what: str = "file", max_bytes: int | None = MAX_DATA_BYTES) -> bytes:
    """SHA-256 digest of the regular input file ``path``, read in pieces (checked as :func:`read_input_bytes`)."""
    import hashlib

    h = hashlib.sha256()
    with _open_input(path, what, max_bytes) as (p, fd):
        for b in _chunks(p, fd, what, max_bytes):
            h.update(b)
    return h.digest()


# --------------------------------------------------------------------------------------------- helpers


def _is_within(child: Path, parent: Path) -> bool:
    try:
        child.relative_to(parent)
        return True
    except ValueError:
        return False


def _real(p) -> Path:
    """Absolute path with symlinks resolved; never raises (a symlink loop stays as it is)."""
    return Path(os.path.realpath(os.fspath(p)))


def _check_not_input(target: Path, inputs: Iterable, what: str) -> None:
    t = _real(target)
    for inp in inputs or ():
        if inp is None or str(inp) == "":
            continue
        ip = _real(inp)
        if ip == t or _is_within(ip, t):
            raise OutputError(
                f"{what} {target} contains the input {inp}; outputs could overwrite it; choose another output location"
            )


def _check_target_kind(target: Path, want_dir: bool, what: str) -> None:
    try:
        st = target.stat()
    except FileNotFoundError:
        if target.is_symlink():
            raise OutputError(f"{what} {target} is a dangling symbolic link; remove it or choose another") from None
        return
    except OSError as exc:
        raise OutputError(f"{what} {target}: {exc.strerror or exc}") from None
    if want_dir and not stat.S_ISDIR(st.st_mode):
        kind = "a regular file" if stat.S_ISREG(st.st_mode) else "a FIFO, socket or device"
        raise OutputError(f"{what} {target} exists and is {kind}, not a folder; choose a folder")
    if not want_dir and not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO, socket or device"
        raise OutputError(
            f"{what} {target} exists and is {kind}, not a regular file; it is never replaced: choose a file name"
        )


class _Lock:
    """An exclusive ``flock`` on ``DIR/../.casadical-lock-NAME``; released when the process dies."""

    def __init__(self, target: Path):
        self.path = target.parent / f"{_LOCK_PREFIX}{target.name}"
        self.fd: int | None = None

    def acquire(self, what: str) -> None:
        import fcntl

        while True:
            try:  # O_NOFOLLOW: a link planted at the lock's name must not create or open a file elsewhere
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o600)
            except OSError as exc:
                if exc.errno != errno.ELOOP:
                    raise
                raise OutputError(
                    f"{self.path} is a symbolic link; casadical's lock is never opened through a link: remove it"
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise OutputError(
                        f"another casadical run is writing {what} (lock {self.path}); "
                        "wait for it to finish or choose another output"
                    ) from None
                raise
            # the holder before us may have unlinked the file after we opened it: retry on a fresh inode
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.fd = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        os.close(self.fd)
        self.fd = None


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


def _remove_stale_tmp(parent: Path, name: str) -> None:
    """Temporary folders of earlier runs into the same target that were killed (we hold its lock)."""
    prefix = f"{_TMP_PREFIX}{name}-"
    with contextlib.suppress(OSError):
        for entry in parent.iterdir():
            if entry.name.startswith(prefix) and entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)


def preflight(out_dir: str | os.PathLike, inputs: Iterable = (), folder: bool = True) -> None:
    """Refuse a bad output target before any work is done (same checks as entering the set)."""
    if out_dir is None or str(out_dir).strip() == "":
        raise OutputError("the output name is empty; give --out")
    what = "output folder" if folder else "output file"
    _check_target_kind(Path(out_dir), folder, what)
    (_check_not_input if folder else _check_not_input_file)(Path(out_dir), inputs, what)
    if folder and Path(out_dir).is_dir():  # an altered manifest, a planted link: refused before the work
        for name in read_manifest(out_dir):
            _check_inside(Path(out_dir), name, leaf=False)


def read_manifest(out: str | os.PathLike) -> dict[str, str]:
    """The manifest of the output folder ``out`` (name → writing command), ``{}`` if there is none.

    Raises :class:`OutputError` naming the manifest for one that is not a
    regular file, cannot be parsed, or has an entry that is not a plain name
    inside the set (``../x``, ``/abs``, ``a/./b``...): such a manifest was
    altered, and nothing is ever removed or replaced through it.
    """
    out = Path(out)
    m = out / MANIFEST
    try:
        st = os.lstat(m)
    except FileNotFoundError:
        return {}
    except OSError as exc:
        raise OutputError(f"{m}: cannot read the manifest: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_TEXT_BYTES:
        raise OutputError(
            f"{m}: the manifest is not a regular file (a link, folder, FIFO or device) or is too "
            "large; remove it (and the files casadical wrote) or choose another output folder"
        )
    try:
        data = json.loads(read_input_bytes(m, "manifest", MAX_TEXT_BYTES).decode("utf-8"))
        files = data.get("files", {})
        files = {str(k): str(v) for k, v in files.items()} if isinstance(files, dict) else {}
    except FileNotFoundError:
        return {}
    except (ValueError, AttributeError, RecursionError):
        raise OutputError(
            f"{m}: unreadable manifest; remove it (and the files casadical wrote) or choose another output folder"
        ) from None
    for name in files:
        if not _plain_name(name):
            raise OutputError(
                f"{m}: entry {_echo(name)} is not a plain file name inside {out} "
                "(the manifest was altered); nothing is removed through it: remove the "
                "manifest (and the files casadical wrote) or choose another output folder"
            )
    return files


def _check_inside(out: Path, name: str, leaf: bool = True) -> None:
    """Refuse ``name`` if a folder on its way inside ``out`` is a link or a file, or it is not a regular file."""
    rel = name.split("/")
    for k in range(1, len(rel)):  # every component inside the set, not only the last
        d = out.joinpath(*rel[:k])
        try:
            st = os.lstat(d)
        except FileNotFoundError:
            break
        if not stat.S_ISDIR(st.st_mode):
            kind = "a symbolic link" if stat.S_ISLNK(st.st_mode) else "not a folder"
            raise OutputError(
                f"{d} is {kind} inside the output folder; casadical never writes through it: "
                "remove it or choose another output folder"
            )
    dest = out / name
    if leaf and (dest.is_symlink() or (dest.exists() and not dest.is_file())):
        raise OutputError(f"{dest} is not a regular file; it is never replaced: remove it")


# ---------------------------------------------------------------------------------------------- OutputSet


class OutputSet:
    """Write a command's output files into ``out_dir`` as one atomic set.

    Parameters
    ----------
    out_dir
        Target folder (created with its parents if needed).
    command
        Name of the writing command; the manifest records it per file, so
        stale files are removed only among those this command wrote.
    inputs
        Input paths of the command; an ``out_dir`` containing one is refused.
    adopt
        Allow replacing existing files that the manifest does not list (by
        default that is refused, since casadical did not write them).
    """

    def __init__(self, out_dir: str | os.PathLike, command: str, inputs: Iterable = (), adopt: bool = False):
        if out_dir is None or str(out_dir).strip() == "":
            raise OutputError("the output folder name is empty; give --out DIR")
        self.out = Path(out_dir)
        self.command = command
        self.inputs = list(inputs or ())
        self.adopt = adopt
        self.tmp: Path | None = None
        self._lock = _Lock(self.out.absolute())
        self._written: set[str] = set()  # every name written in this session (including checkpoints)
        self._pending: set[str] = set()  # names in tmp not yet moved in
        self._discarded = False
        self.committed: list[Path] = []

    # -- context protocol
    def __enter__(self) -> OutputSet:
        what = "output folder"
        _check_target_kind(self.out, True, what)
        _check_not_input(self.out, self.inputs, what)
        parent = self.out.absolute().parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise OutputError(f"cannot create {self.out}: {parent} is not a folder") from None
        self._lock.acquire(str(self.out))
        try:
            if self.out.is_dir():
                self._read_manifest()  # an altered manifest is refused before any work is done
            _remove_stale_tmp(parent, self.out.name)
            self.tmp = Path(tempfile.mkdtemp(prefix=f"{_TMP_PREFIX}{self.out.name}-", dir=parent))
        except BaseException:
            self._lock.release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> Literal[False]:
        try:
            if exc_type is None and not self._discarded:
                self._commit(final=True)
        finally:
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
                self.tmp = None
            self._lock.release()
        return False

    # -- writing
    def path(self, name: str) -> Path:
        """Path in the temporary folder to write the output ``name`` (relative, may contain '/')."""
        if self.tmp is None:
            raise RuntimeError("OutputSet.path() outside its 'with' block")
        rel = Path(name)
        if rel.is_absolute() or ".." in rel.parts or not rel.parts or name == MANIFEST:
            raise ValueError(f"output name {name!r} must be a relative path inside the output folder")
        p = self.tmp / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        key = rel.as_posix()
        self._written.add(key)
        self._pending.add(key)
        return p

    def write_text(self, name: str, text: str, encoding: str = "utf-8") -> Path:
        """Write ``text`` as the output ``name``; returns its final path."""
        self.path(name).write_text(text, encoding=encoding)
        return self.out / name

    def write_bytes(self, name: str, data: bytes) -> Path:
        """Write ``data`` as the output ``name``; returns its final path."""
        self.path(name).write_bytes(data)
        return self.out / name

    def write_csv(self, name: str, df, **kw) -> Path:
        """``df.to_csv`` into the output ``name`` (``index=False`` unless given); returns its final path."""
        kw.setdefault("index", False)
        df.to_csv(self.path(name), **kw)
        return self.out / name

    def discard(self) -> None:
        """Write nothing: the target stays as it was when the block ends."""
        self._discarded = True

    def checkpoint(self) -> list[Path]:
        """Move the files written so far into the target now (batch commands, after each finished run)."""
        return self._commit(final=False)

    # -- commit
    def _read_manifest(self) -> dict[str, str]:
        return read_manifest(self.out)

    def _check_dest(self, n: str) -> None:
        _check_inside(self.out, n)

    def _commit(self, final: bool) -> list[Path]:
        assert self.tmp is not None
        manifest = self._read_manifest() if self.out.is_dir() else {}
        names = sorted(self._pending)
        for n in names:
            if not (self.tmp / n).is_file():
                raise OutputError(f"output {n} was announced but not written")
            dest = self.out / n
            if n not in manifest and not self.adopt and (dest.exists() or dest.is_symlink()):
                raise OutputError(
                    f"{dest} exists and was not written by casadical (not in {MANIFEST}); "
                    "move it away or choose another output folder"
                )
            self._check_dest(n)
        stale = [n for n, cmd in manifest.items() if final and cmd == self.command and n not in self._written]
        for n in stale:
            self._check_dest(n)
        new_manifest = {n: c for n, c in manifest.items() if n not in stale}
        new_manifest.update({n: self.command for n in names})
        mtmp = self.tmp / (MANIFEST + ".new")
        mtmp.write_text(
            json.dumps({"format": "casadical-outputs 1", "files": dict(sorted(new_manifest.items()))}, indent=1) + "\n",
            encoding="utf-8",
        )
        self.out.mkdir(parents=True, exist_ok=True)
        moved = []
        root = os.open(self.out, _DIR_FLAGS & ~os.O_NOFOLLOW)  # --out itself may be a link the user chose
        try:
            with held():
                checkpoint()  # a Ctrl-C swallowed on the way (casadical.signals) must not let outputs land
                for n in names:  # renames relative to folder descriptors opened without following links
                    with _subdir(root, n, self.out, create=True) as (fd, leaf):
                        os.replace(self.tmp / n, leaf, dst_dir_fd=fd)
                    moved.append(self.out / n)
                for n in stale:
                    with contextlib.suppress(FileNotFoundError), _subdir(root, n, self.out, create=False) as (fd, leaf):
                        os.unlink(leaf, dir_fd=fd)
                os.replace(mtmp, MANIFEST, dst_dir_fd=root)
                with contextlib.suppress(OSError):
                    os.fsync(root)
        finally:
            os.close(root)
        self._pending.clear()
        self.committed.extend(moved)
        return moved


_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


def _echo(text: str, limit: int = 80) -> str:
    t = str(text)
    return repr(t) if len(t) <= limit else repr(t[:limit]) + f"... ({len(t)} characters)"


def _plain_name(name: str) -> bool:
    """A manifest entry casadical could have written: relative, '/'-separated, no '.', '..' or empty parts."""
    if not name or name.startswith("/") or "\0" in name or "\\" in name or name == MANIFEST:
        return False
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        return False
    parts = name.split("/")
    return all(p not in ("", ".", "..") and not p.startswith((_TMP_PREFIX, _LOCK_PREFIX)) for p in parts)


@contextlib.contextmanager
def _subdir(root: int, name: str, out: Path, create: bool) -> Iterator[tuple[int, str]]:
    """Descriptor of the folder holding ``name`` below ``root`` (no link followed) and the file's own name."""
    *dirs, leaf = name.split("/")
    fd = os.dup(root)
    try:
        for k, d in enumerate(dirs):
            try:
                nfd = os.open(d, _DIR_FLAGS, dir_fd=fd)
            except FileNotFoundError:
                if not create:
                    raise
                os.mkdir(d, 0o777, dir_fd=fd)
                nfd = os.open(d, _DIR_FLAGS, dir_fd=fd)
            except OSError as exc:  # ELOOP: a symbolic link; ENOTDIR: a file
                raise OutputError(
                    f"{out.joinpath(*dirs[: k + 1])} is a symbolic link or not a folder inside the "
                    "output folder; casadical never writes through it: remove it"
                ) from exc
            os.close(fd)
            fd = nfd
        yield fd, leaf
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------------------ single files


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, inputs: Iterable = (), what: str = "output file") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error it is removed.

    An existing ``path`` that is not a regular file (a FIFO, a device such as
    ``/dev/full``, a folder) is refused, never renamed over; so is a path
    that is one of ``inputs``.
    """
    if path is None or str(path).strip() == "":
        raise OutputError(f"the {what} name is empty")
    target = Path(path)
    _check_target_kind(target, False, what)
    _check_not_input_file(target, inputs, what)
    parent = target.absolute().parent
    if not parent.is_dir():
        raise OutputError(f"{what} {target}: folder {parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f"{_TMP_PREFIX}{target.name}-", dir=parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
    try:
        yield tmp_path
        with held():
            checkpoint()
            os.replace(tmp_path, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()


def _check_not_input_file(target: Path, inputs: Iterable, what: str) -> None:
    t = _real(target)
    for inp in inputs or ():
        if inp is not None and str(inp) != "" and _real(inp) == t:
            raise OutputError(f"{what} {target} is also an input; choose another file name")


def atomic_write_text(path: str | os.PathLike, text: str, inputs: Iterable = ()) -> Path:
    """Replace ``path`` by ``text`` atomically (batch tables rewritten after each run)."""
    with atomic_file(path, inputs) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def atomic_write_csv(path: str | os.PathLike, df, inputs: Iterable = (), **kw) -> Path:
    """``df.to_csv`` to ``path`` atomically (``index=False`` unless given)."""
    kw.setdefault("index", False)
    with atomic_file(path, inputs) as tmp:
        df.to_csv(tmp, **kw)
    return Path(path)
