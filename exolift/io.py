"""Writing results atomically: a file or a folder appears complete or not at all.

The one atomic writer of exolift. Everything is written to a temporary name beside its
destination and renamed into place, so a crash, a ``kill -9`` or an exception leaves either
the old result or the new one, never half of one. What is written is readable by others
(mode ``0666`` / ``0777`` less the umask), like any file a program creates.

Outputs never destroy anything: an output folder is new, or one exolift wrote itself (it holds
:data:`MARKER`) replaced only when asked (``--overwrite``); anything else (a folder exolift did
not write, a file, the current folder, the home folder) is refused by :func:`check_output`
before any work starts. Temporary folders are named ``.NAME.tmp-PID-*``, removed on an
exception or SIGTERM (:func:`termination_raises`), and, if the writer was killed outright, at
the next write of the same output (:func:`clean_stale`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from exolift.errors import ExoliftError


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _publish(path: Path, *, folder: bool) -> None:
    """Give a temporary file or folder the mode a plain ``open``/``mkdir`` would have."""
    os.chmod(path, (0o777 if folder else 0o666) & ~_umask())


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it replaces ``path`` when the block succeeds.

    For writers that take a file name (parquet, video); the temporary name keeps the suffix,
    for writers that choose the format by it. On an exception the temporary file is removed
    and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        _publish(tmp, folder=False)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    return write_bytes_atomic(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_dir(
    out: str | Path, *, overwrite: bool = False, kind: str = "output", flag: str = "--out"
) -> Iterator[Path]:
    """Yield a temporary folder beside ``out`` that becomes ``out`` when the block succeeds.

    ``out`` must be new (or an empty folder), or a folder exolift wrote itself (it carries
    :data:`MARKER`), which is replaced only with ``overwrite`` or when it lies inside another
    folder exolift wrote (a campaign's figures, its trial folders). Anything else is refused
    with an :class:`OutputError` before the block runs (see :func:`check_output`). The new
    folder gets the marker. On an exception (SIGTERM included: see
    :func:`termination_raises`) the temporary folder is removed and ``out`` is left as it was.
    """
    out = Path(out)
    check_output(out, overwrite=overwrite or _inside_output(out), flag=flag)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    try:
        yield tmp
        # someone may have created ``out`` meanwhile: check again before replacing anything
        check_output(out, overwrite=overwrite or _inside_output(out), flag=flag, clean=False)
        write_marker(tmp, kind=kind)
        _publish(tmp, folder=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# What exolift may write: new folders, or its own outputs


class OutputError(ExoliftError):
    """An output exolift may not write (not its own, a file, the current folder, no space)."""


def terminated(signum: int = signal.SIGTERM) -> KeyboardInterrupt:
    """The exception a SIGTERM (or SIGHUP) raises: a ``KeyboardInterrupt`` (not an
    ``Exception``, so no ``except Exception`` swallows it) carrying ``signum``; ``with
    atomic_dir(...)`` blocks clean up on it as on Ctrl-C."""
    exc = KeyboardInterrupt(f"stopped by {signal.Signals(signum).name}")
    exc.signum = int(signum)
    return exc


#: The file inside every folder exolift writes: JSON saying what wrote it.
MARKER = ".exolift-output"
#: Names exolift keeps inside its folders that are not results.
HIDDEN = (MARKER, ".exolift-lock")

_DEBRIS = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)(?:-.*)?$")


def write_marker(folder: str | Path, *, kind: str = "output") -> Path:
    """Mark ``folder`` as written by exolift (``MARKER``: writer, version, command, time)."""
    from exolift import __version__

    info = {
        "written_by": "exolift",
        "version": __version__,
        "kind": kind,
        "command": ["exolift", *sys.argv[1:]] if sys.argv and sys.argv[0] else [],
        "pid": os.getpid(),
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    path = Path(folder) / MARKER
    path.write_text(json.dumps(info, indent=2))
    return path


def read_marker(folder: str | Path) -> dict | None:
    """What :func:`write_marker` wrote in ``folder``; ``None`` if exolift did not write it."""
    try:
        info = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) and info.get("written_by") == "exolift" else None


def written_by_exolift(folder: str | Path) -> bool:
    """Whether ``folder`` is a folder exolift wrote (it holds a valid :data:`MARKER`)."""
    p = Path(folder)
    return p.is_dir() and not p.is_symlink() and read_marker(p) is not None


def _inside_output(out: Path) -> bool:
    return any(written_by_exolift(a) for a in Path(os.path.abspath(out)).parents)


def special_path(resolved: Path) -> str | None:
    """Why ``resolved`` may never be replaced, or ``None``."""
    try:
        cwd = Path.cwd().resolve()
    except OSError:  # the current folder was removed
        cwd = None
    if resolved == Path(resolved.anchor):
        return "the root folder"
    with contextlib.suppress(RuntimeError, KeyError):
        if resolved == Path.home().resolve():
            return "your home folder"
    if cwd is None:
        return None
    if resolved == cwd:
        return "the current folder"
    if cwd.is_relative_to(resolved):
        return "a folder that contains the current folder"
    return None


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(out: str | Path) -> list[str]:
    """Remove what an interrupted write of ``out`` left beside it; returns the names removed.

    Temporary folders ``.NAME.tmp-PID-*`` and ``.NAME.old-PID`` whose writer ``PID`` is no
    longer running. A stale ``.old`` folder with ``out`` missing (killed between the two
    renames) is put back as ``out`` instead.
    """
    out = Path(out)
    parent = out.parent
    removed: list[str] = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _DEBRIS.match(p.name)
        if not m or m["name"] != out.name or _pid_alive(int(m["pid"])) or p.is_symlink():
            continue
        if not p.is_dir():
            continue
        if m["kind"] == "old" and not os.path.lexists(out):
            os.replace(p, out)
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p.name)
    return removed


def _existing_ancestor(p: Path) -> Path:
    for a in (p, *p.parents):
        if os.path.lexists(a):
            return a
    return Path(p.anchor)


def _writable_parent(out, resolved: Path, flag: str) -> Path:
    """The nearest existing folder above ``resolved``, refused unless exolift can write in it."""
    base = _existing_ancestor(resolved.parent)
    if not base.is_dir():
        raise OutputError(f"{flag} {out}: {base} is a file, not a folder; pass another path")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {out}: cannot write in {base}; pass a folder you can write")
    return base


def check_output(
    out: str | Path,
    *,
    overwrite: bool = False,
    size_bytes: int = 0,
    flag: str = "--out",
    clean: bool = True,
) -> Path:
    """Refuse, before any work starts, an output folder exolift may not write; returns it.

    Allowed: a new folder (its parents are created), an empty folder, or, with ``overwrite``,
    a folder exolift wrote itself. Refused with a one-line :class:`OutputError` naming the
    path and the fix: a file, a symbolic link, an existing folder exolift did not write, the
    current folder or one containing it, the home folder, the root; a parent that cannot be
    written; less free space than ``size_bytes`` (a rough estimate of the output). With
    ``clean``, stale temporary folders of an earlier, killed write of ``out`` are removed.
    """
    p = Path(out)
    if not str(out).strip():
        raise OutputError(f"{flag} is empty; pass a new folder")
    resolved = p.resolve()
    why = special_path(resolved)
    if why:
        raise OutputError(
            f"{flag} {out} is {why}; exolift writes a folder of its own: "
            f"pass a new one, e.g. {flag} {p / 'results'}"
        )
    if p.is_symlink():
        raise OutputError(
            f"{flag} {out} is a symbolic link; pass the folder it points to or a new folder"
        )
    if os.path.lexists(p):
        if not p.is_dir():
            raise OutputError(
                f"{flag} {out} is a file; exolift never replaces a file: pass a new folder"
            )
        if read_marker(p) is not None:
            if not overwrite:
                raise OutputError(
                    f"{flag} {out} holds earlier exolift output; pass --overwrite to replace it "
                    "or choose a new folder"
                )
        else:
            try:
                foreign = any(n not in HIDDEN for n in os.listdir(p))
            except OSError as exc:
                raise OutputError(f"{flag} {out} cannot be read ({exc.strerror})") from None
            if foreign:
                raise OutputError(
                    f"{flag} {out} exists and was not written by exolift; choose a new folder "
                    "(exolift replaces only its own outputs, with --overwrite)"
                )
    base = _writable_parent(out, resolved, flag)
    if size_bytes > 0:
        free = shutil.disk_usage(base).free
        if free < size_bytes:
            raise OutputError(
                f"{flag} {out}: only {free / 1e6:.0f} MB free in {base}, about "
                f"{size_bytes / 1e6:.0f} MB needed; free some space or pass another folder"
            )
    if clean:
        clean_stale(p)
    return p


def check_output_file(path: str | Path, *, overwrite: bool = False, flag: str = "--out") -> Path:
    """Refuse a single-file output that would destroy something, before any work starts.

    ``path`` must be new, or a JSON file exolift wrote (it names ``versions.exolift``), and
    that one is replaced only with ``overwrite``; a folder, a special path, an unwritable
    parent are refused (:class:`OutputError`, one line).
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{flag} {path} is a folder; pass a file name")
    if path.exists() or path.is_symlink():
        try:
            ours = "exolift" in json.loads(path.read_text()).get("versions", {})
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise OutputError(
                f"{flag} {path} exists and was not written by exolift; choose a new file"
            )
        if not overwrite:
            raise OutputError(
                f"{flag} {path} holds earlier exolift output; pass --overwrite to replace it "
                "or choose a new file"
            )
    _writable_parent(path, path.resolve(), flag)
    return path


@contextlib.contextmanager
def termination_raises() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise :func:`terminated` (a ``KeyboardInterrupt``,
    as SIGINT does), so ``with atomic_dir(...)`` blocks remove their temporary folders.

    Installs the handlers only in the main thread; the previous ones come back afterwards.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise terminated(signum)

    old = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        old[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
