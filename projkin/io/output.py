"""The ``-o`` contract of docs/interface.md: every writer goes through `write_output`. A regular
file is replaced atomically (a temporary file in the same directory, then ``os.replace``), so an
interrupted run never leaves a half-written file; symlinks are followed, FIFOs and devices are
written in place, ``-`` is stdout."""

from __future__ import annotations

import io
import os
import stat as stat_mod
import tempfile
import time
from pathlib import Path

STDOUT = "-"  # ``-o -``: write to standard output


def _blocked_signals():
    """Context: SIGINT/SIGTERM held back (delivered right after) while a regular file is
    replaced, so an interrupt never leaves a temporary file behind nor half a rename."""
    import contextlib
    import signal

    @contextlib.contextmanager
    def held():
        sigs = {signal.SIGINT, signal.SIGTERM}
        try:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
        except (AttributeError, OSError, ValueError):  # not POSIX
            yield
            return
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)

    return held()


def is_stdout(path: str | os.PathLike) -> bool:
    """Whether ``-o path`` means standard output: ``-``, or the very file (or pipe) that stdout
    is (``/dev/stdout``, ``/proc/self/fd/1``, or the file stdout is redirected to)."""
    if str(path) == STDOUT:
        return True
    import sys

    try:
        a, b = os.stat(path), os.fstat(sys.stdout.fileno())
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def output_target(path: str | os.PathLike) -> Path | None:
    """Where ``-o PATH`` writes, checked before any long work: the file a symlink chain leads to
    (created if new), or None for ``-`` (stdout). ValueError naming ``path`` if it cannot be
    written: its directory is missing, it is a directory, or a symlink loop."""
    if is_stdout(path):
        return None
    p = Path(path)
    try:
        if p.exists() and not p.is_dir() and not stat_mod.S_ISREG(os.stat(p).st_mode):
            # A FIFO or device, however linked (``/dev/stdout`` → ``/proc/self/fd/1`` → a pipe
            # that names no path): opened as given, the kernel follows the links.
            return p
    except OSError:
        pass
    try:
        target = Path(os.path.realpath(p, strict=False))
    except (OSError, RuntimeError) as e:  # a symlink loop
        raise ValueError(f"{path}: cannot write: {getattr(e, 'strerror', None) or e}") from None
    if not target.parent.is_dir():
        own = p.parent if str(p.parent) else Path(".")
        where = f"directory {str(own)!r}" if not own.is_dir() else f"its target's directory {str(target.parent)!r}"
        raise ValueError(f"{path}: cannot write: {where} does not exist")
    if target.is_dir():
        raise ValueError(f"{path}: cannot write: is a directory")
    return target


def write_output(path: str | os.PathLike, text: str | bytes) -> None:
    """Write ``text`` to ``path`` as every ``-o PATH`` does (docs/interface.md).

    - ``-``: standard output (flushed).
    - A symlink is followed: its target is written, the link is kept.
    - A FIFO, character or block device (``/dev/stdout``, a pipe to a logger) is written in
      place: opened and written, never replaced.
    - A regular file, or a new one, is replaced atomically: a temporary file in the same
      directory, then a rename, with the old file's permissions kept. Readers never see a
      partial file, and on any error (or a signal) the old file is untouched.

    Errors are ``ValueError("<path>: cannot write: ...")``.
    """
    data = text.encode("utf-8") if isinstance(text, str) else bytes(text)
    target = output_target(path)
    if target is None:
        import sys

        stream = getattr(sys.stdout, "buffer", None)
        if stream is None:
            sys.stdout.write(data.decode("utf-8"))
        else:
            sys.stdout.flush()
            stream.write(data)
        sys.stdout.flush()
        return
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
    if st is not None and not stat_mod.S_ISREG(st.st_mode):
        # A FIFO or a device: writing is the point; a rename would replace the node.
        if stat_mod.S_ISSOCK(st.st_mode):
            raise ValueError(f"{path}: cannot write: is a socket")
        try:
            fd = os.open(target, os.O_WRONLY | getattr(os, "O_NOCTTY", 0))
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view) :]
            finally:
                os.close(fd)
        except OSError as e:
            raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
        return
    parent = target.parent
    remove_stale_temps(target)
    with _blocked_signals():
        try:
            # The writer's pid in the name: a later run knows a killed writer's file from a live one's.
            fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp")
        except OSError as e:
            raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            if st is not None:
                mode = stat_mod.S_IMODE(st.st_mode)
            else:  # mkstemp makes the file 0600; give it the mode a plain open() would
                umask = os.umask(0)
                os.umask(umask)
                mode = 0o666 & ~umask
            os.chmod(tmp, mode)
            os.replace(tmp, target)
        except BaseException as e:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            if isinstance(e, OSError):
                raise ValueError(f"{path}: cannot write: {e.strerror or e}") from None
            raise


#: A temporary file without a writer's pid (older versions) is stale after this long (s).
STALE_TEMP_S = 600.0


def remove_stale_temps(target: Path) -> list[Path]:
    """Remove the temporary files that killed writers of ``target`` left beside it
    (``.NAME.PID.XXXX.tmp`` whose process is gone; ``.NAME.XXXX.tmp`` older than
    ``STALE_TEMP_S``); a live writer's file stays. Returns the files removed."""
    removed: list[Path] = []
    prefix = f".{target.name}."
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return removed
    now = time.time()
    for e in entries:
        if not (e.name.startswith(prefix) and e.name.endswith(".tmp")):
            continue
        pid_part = e.name[len(prefix) :].split(".", 1)[0]
        try:
            if pid_part.isdigit() and "." in e.name[len(prefix) :].removesuffix(".tmp"):
                if _alive(int(pid_part)):
                    continue
            elif now - e.stat(follow_symlinks=False).st_mtime < STALE_TEMP_S:
                continue
            if not e.is_file(follow_symlinks=False):
                continue
            os.unlink(e.path)
            removed.append(Path(e.path))
        except OSError:
            pass  # gone meanwhile, or not ours to remove
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # someone else's process (or an absurd number): leave its file alone
    return True


write_atomic = write_output  # the historical name (same contract)
