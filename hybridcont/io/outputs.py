"""Output files: checked before the work, locked while written, replaced atomically.

Every command that writes a file checks its output paths *before* it starts computing
(:func:`check_output`): a folder given where a file is expected, a missing or read-only folder,
a file in place of a folder, the wrong suffix, a file that is also an input (a start file) or
that another run is writing are one-line errors (exit status 2) and nothing is written.

Two ways of writing keep a valid file at every moment:

- **whole files** (plots, parameter files, ``simulate --out``, synthetic data) are written to a
  temporary name in the same folder and moved into place when complete
  (:func:`atomic_output`, :func:`write_text_atomic`): an interrupted write leaves the old file
  (or none), never half a file;
- **streams** (continuation branches, basins, sweeps, appended point by point) hold an exclusive
  lock on the output (:func:`lock_output`), taken *before* the file is opened for writing, for
  as long as they write.  A second run with the same output is refused without touching the file.
  A new stream file is created under a temporary name and moved into place once it is a valid
  (empty) file; from then on every flushed point is in it.

Locks are ``flock`` locks on a small file in a per-user folder of the temporary directory, named
after the output's absolute path: the kernel releases them when the process ends, however it
ends (SIGKILL included), so a killed run never blocks the next one, and the output's folder
holds nothing but the output.
"""
from __future__ import annotations

import atexit
import contextlib
import hashlib
import os
import tempfile
from pathlib import Path

from ..errors import InputError

__all__ = ["check_output", "lock_output", "release_output", "atomic_output", "write_text_atomic", "same_file",
           "OutputLockedError"]


class OutputLockedError(InputError):
    """The output file is being written by another running process."""


# --------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------
def _existing_ancestor(p: Path) -> Path:
    a = p
    while not a.exists() and a != a.parent:
        a = a.parent
    return a


def _probe_writable(folder: Path, what: str, target: Path):
    """Create and remove a file in ``folder``: the only test that is true for every user
    (root included), read-only mounts and full disks."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".hybridcont-probe-")
    except OSError as exc:
        raise InputError(f"{what} {target}: cannot write into the folder {folder} ({exc.strerror or exc}); "
                         f"choose a writable place") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def same_file(a, b) -> bool:
    """True when paths ``a`` and ``b`` name the same file (existing or not)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def check_output(path, *, what: str = "--out", kind: str = "file", suffixes=None, inputs=(),
                 lock: bool = False) -> Path:
    """Check that ``path`` can be written, before any work; returns it as a Path.

    ``kind``: ``"file"`` or ``"folder"`` (a folder the command writes files into).
    ``suffixes``: allowed file suffixes (e.g. ``(".png",)``); the first is suggested.
    ``inputs``: ``(path, description)`` pairs of files the command reads: writing onto one of
    them is refused (e.g. the start file of a continuation).  ``lock``: also take the output's
    lock (:func:`lock_output`), held until :func:`release_output` or the end of the process.
    Raises :class:`InputError` (one line: the path, the cause, the fix)."""
    if path is None or not str(path).strip():
        raise InputError(f"{what}: empty path; give a file name")
    p = Path(str(path)).expanduser()
    if kind == "file":
        if p.is_dir():
            ex = f"{p}/result{suffixes[0]}" if suffixes else f"{p}/result"
            raise InputError(f"{what} {p} is a folder; give a file name, e.g. {ex}")
        if suffixes and p.suffix.lower() not in tuple(s.lower() for s in suffixes):
            raise InputError(f"{what} {p}: the file name must end in {' or '.join(suffixes)}, e.g. "
                             f"{p.with_suffix(suffixes[0]).name if p.name else 'result' + suffixes[0]}")
        if p.exists() and not p.is_file():
            raise InputError(f"{what} {p} exists and is not a regular file; choose another name")
        if p.is_file() and not os.access(p, os.W_OK):
            raise InputError(f"{what} {p} exists and is read-only; choose another name or make it writable")
        for other, desc in inputs or ():
            if other is not None and same_file(p, other):
                raise InputError(f"{what} {p} is also {desc}; writing it would replace what is read from it: "
                                 f"write to another file")
        folder = p.parent
    elif kind == "folder":
        if p.exists() and not p.is_dir():
            raise InputError(f"{what} {p} is a file, not a folder; give a folder name")
        folder = p
    else:  # pragma: no cover - programming error
        raise ValueError(kind)
    anc = _existing_ancestor(folder if str(folder) else Path("."))
    if not anc.is_dir():
        raise InputError(f"{what} {p}: {anc} is a file, not a folder; choose another path")
    _probe_writable(anc, what, p)
    if lock and kind == "file":
        lock_output(p, what=what)
    return p


# --------------------------------------------------------------------------
# locks
# --------------------------------------------------------------------------
_HELD: dict = {}  # absolute output path -> [fd, count, lock file]


def _lock_dir() -> Path:
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    d = Path(tempfile.gettempdir()) / f"hybridcont-{uid}-locks"
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    return d


def _key(path) -> str:
    return str(Path(os.path.abspath(Path(path).expanduser())).resolve())


def lock_output(path, *, what: str = "--out") -> str:
    """Take the exclusive lock of output ``path`` (re-entrant within a process).

    Raises :class:`OutputLockedError` when another process holds it; the output itself is
    never opened here.  Returns the key to give :func:`release_output`.  (Without ``fcntl``,
    i.e. on Windows, outputs are not locked.)"""
    key = _key(path)
    held = _HELD.get(key)
    if held is not None:
        held[1] += 1
        return key
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        _HELD[key] = [None, 1, None]
        return key
    try:
        lf = _lock_dir() / (hashlib.sha256(key.encode()).hexdigest()[:32] + ".lock")
    except OSError as exc:
        raise InputError(f"{what} {path}: cannot create the lock folder in {tempfile.gettempdir()} ({exc}); set "
                         f"TMPDIR to a writable folder") from None
    for _ in range(20):  # the lock file may be unlinked by its holder between open and flock
        fd = os.open(lf, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                other = os.pread(fd, 200, 0).decode(errors="replace").split("\n")[0]
            except OSError:
                other = ""
            os.close(fd)
            who = f" (process {other})" if other.strip() else ""
            raise OutputLockedError(f"{what} {path} is being written by another run{who}; wait for it to end or "
                                    f"write to another file") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lf).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    else:  # pragma: no cover
        raise OutputLockedError(f"{what} {path}: cannot take its lock; try again")
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n{key}\n".encode(), 0)
    _HELD[key] = [fd, 1, lf]
    return key


def release_output(path_or_key) -> None:
    """Release one hold of an output lock; the last release removes the lock file."""
    key = path_or_key if path_or_key in _HELD else _key(path_or_key)
    held = _HELD.get(key)
    if held is None:
        return
    held[1] -= 1
    if held[1] > 0:
        return
    fd, _, lf = _HELD.pop(key)
    if fd is None:  # pragma: no cover - no locking on this system
        return
    with contextlib.suppress(OSError):
        os.unlink(lf)  # while still holding it: a waiting process re-checks the inode
    with contextlib.suppress(OSError):
        os.close(fd)


def held_outputs() -> set:
    """Keys of the output locks this process holds (see :func:`release_outputs_since`)."""
    return set(_HELD)


def release_outputs_since(before: set) -> None:
    """Release every lock taken since ``before = held_outputs()`` (the end of a command)."""
    for key in list(_HELD):
        if key not in before:
            _HELD[key][1] = 1
            release_output(key)


def _release_all():
    for key in list(_HELD):
        _HELD[key][1] = 1
        release_output(key)


def _forget_in_child():
    """A forked worker drops its copies of the lock descriptors (the parent's keep the locks) and
    never releases (unlinks) its parent's locks."""
    for fd, _, _ in _HELD.values():
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)
    _HELD.clear()


atexit.register(_release_all)
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_child)


@contextlib.contextmanager
def locked_output(path, *, what: str = "--out"):
    """``with locked_output(p): ...`` holds the lock of ``p`` for the block."""
    key = lock_output(path, what=what)
    try:
        yield Path(path)
    finally:
        release_output(key)


# --------------------------------------------------------------------------
# atomic replacement
# --------------------------------------------------------------------------
def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def _remove_stale_temporaries(p: Path):
    """Temporaries ``.NAME.<pid>.tmp...`` of ``p`` left by processes that no longer run."""
    prefix = f".{p.name}."
    try:
        names = os.listdir(p.parent if str(p.parent) else ".")
    except OSError:
        return
    for nm in names:
        if not nm.startswith(prefix) or ".tmp" not in nm:
            continue
        pid = nm[len(prefix):].split(".", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # its writer still runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        with contextlib.suppress(OSError):
            os.unlink(p.parent / nm)


def temporary_name(path) -> Path:
    """A fresh temporary name next to ``path`` with the same suffix (matplotlib and h5py read the
    format from it): ``.NAME.<pid>.tmpXXXX.SUFFIX``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(p)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.{os.getpid()}.tmp", suffix=p.suffix)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    return Path(tmp)


def commit_temporary(tmp, path) -> Path:
    """Move a completed temporary file into place (atomic on one file system)."""
    os.replace(tmp, path)
    return Path(path)


@contextlib.contextmanager
def atomic_output(path, *, what: str = "--out"):
    """``with atomic_output(p) as tmp: write(tmp)``: ``tmp`` is moved onto ``p`` when the block
    ends normally and removed when it raises (the old ``p``, if any, is left as it was).
    The output's lock is held meanwhile."""
    p = Path(path)
    try:
        tmp = temporary_name(p)
    except OSError as exc:
        raise InputError(f"{what} {p}: cannot write here ({exc.strerror or exc}); choose another path") from None
    try:
        with locked_output(p, what=what):
            yield tmp
            commit_temporary(tmp, p)
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists():
                tmp.unlink()


def write_text_atomic(path, text: str, *, what: str = "--out") -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    with atomic_output(path, what=what) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)
