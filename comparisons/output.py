"""Output folders that are checked before any work and replaced whole only when a run completes.

Commands that write a folder of results (``run --out``, ``simulate --out``) use this module::

    from comparisons.output import output_folder

    with output_folder(args.out, "--out", command="simulate") as tmp:
        write_everything_into(tmp)          # a fresh, empty folder beside the target
    # here the target holds exactly what was written into tmp, plus the marker file

Rules:

* :func:`prepare_output` is the check alone (``output_folder`` calls it on entry, so a bad
  ``--out`` fails before any work starts). The target may be missing (it is created, with its
  parents), an empty folder, or a folder that holds an earlier result of the same command,
  recognised by the marker file :data:`MARKER` that every command writes with its name.
  Anything else is an :class:`OutputError` (one line naming the option, exit status 2, nothing
  touched): a path that names a file, a folder another command wrote (``run --out`` on a
  simulated log), a non-empty folder that holds anything else (never deleted), a location
  where no folder can be created (``/proc/x``, a parent that is a file, no permission).
* The run writes into a fresh temporary folder ``.<name>.slam-compare-tmp-*`` beside the target
  (same file system, so moving it into place is a rename). When the ``with`` body completes, the
  marker is written and the temporary folder takes the target's place: a missing or empty target
  by one rename; an earlier run by an atomic exchange (Linux ``renameat2(RENAME_EXCHANGE)``;
  elsewhere two renames) after which the earlier run is deleted. Nothing of the earlier run
  stays beside the new one. SIGINT is held back during this move, so Ctrl-C lands before or
  after it, never in between.
* If the body raises (any exception, KeyboardInterrupt included), the temporary folder is
  removed and the target is left exactly as it was.
* If the target was changed during the run into something that is not to be replaced (a file, a
  foreign folder), the run's results are kept in the temporary folder and the OutputError names
  it.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import json
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from .errors import OutputError

__all__ = ["MARKER", "OutputError", "is_run_folder", "marker_command", "output_folder",
           "prepare_output"]

MARKER = ".slam-compare-run"
TMP_INFIX = ".slam-compare-tmp-"
OLD_INFIX = ".slam-compare-old-"


def marker_command(path: str | Path) -> str | None:
    """The command recorded in the marker of a folder a slam-compare command wrote ("run",
    "simulate"), "" for a marker that names none (unreadable), None without a marker."""
    marker = Path(path) / MARKER
    if not marker.is_file():
        return None
    try:
        command = json.loads(marker.read_text(encoding="utf-8")).get("command")
    except (OSError, ValueError, AttributeError):
        return ""
    return command if isinstance(command, str) else ""


def is_run_folder(path: str | Path, command: str | None = None) -> bool:
    """True if ``path`` is a folder written by a slam-compare command (it holds
    :data:`MARKER`), by ``command`` when that is given."""
    recorded = marker_command(path)
    return recorded is not None and (command is None or recorded == command)


def _state(target: Path, holds: Callable[[Path], bool] = is_run_folder) -> str:
    """"missing", "empty", "run" (an earlier run: ``holds(target)``), "other" (a folder another
    slam-compare command wrote), "foreign" (any other non-empty folder) or "file"."""
    if not os.path.lexists(target):
        return "missing"
    if not target.is_dir():
        return "file"
    if holds(target):
        return "run"
    if is_run_folder(target):
        return "other"
    try:
        empty = not any(os.scandir(target))
    except OSError:
        return "foreign"
    return "empty" if empty else "foreign"


def _nearest_existing(path: Path) -> Path:
    for parent in (path, *path.parents):
        if os.path.lexists(parent):
            return parent
    return Path(path.anchor or ".")


def prepare_output(path: str | Path, option: str = "--out", *, command: str = "run",
                   holds: Callable[[Path], bool] | None = None,
                   holds_what: str | None = None) -> Path:
    """The absolute target folder of ``path``, checked (module docstring); raises OutputError.

    holds: recognises a folder of the command's own earlier results, which is accepted (the
    default: a folder whose marker names ``command``; a sweep passes its results folder);
    holds_what names such a folder in the message about a foreign one. A folder that another
    slam-compare command wrote (a simulated log given to ``run --out``) is refused: replacing
    it would delete what that command wrote.
    Creates nothing that stays: whether a folder can be created is tried with a temporary
    folder in the nearest existing ancestor, which is removed again."""
    if path is None or str(path) == "":
        raise OutputError(option, "''", "an output folder is required")
    target = Path(path).expanduser()
    target = Path(os.path.abspath(target))
    if target.is_symlink() and target.is_dir():
        target = target.resolve()
    if holds is None:
        holds = _holds(command)
    if holds_what is None:
        holds_what = f"earlier output of 'slam-compare {command}' (no {MARKER} file)"
    state = _state(target, holds)
    if state == "file":
        raise OutputError(option, path, "is a file, not a folder")
    if state == "other":
        other = marker_command(target)
        what = (f"the output of 'slam-compare {other}'" if other else
                f"a {MARKER} file that names no command")
        raise OutputError(option, path, f"holds {what}, which 'slam-compare {command}' does not "
                          "replace; choose another folder")
    if state == "foreign":
        raise OutputError(option, path, f"is a non-empty folder that holds no {holds_what}; "
                          "choose another folder or empty it")
    base = _nearest_existing(target.parent)
    if not base.is_dir():
        raise OutputError(option, path, f"cannot be created: {base} is not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".slam-compare-probe-", dir=base)
    except OSError as exc:
        raise OutputError(option, path, f"cannot be created ({exc.strerror or exc})") from None
    os.rmdir(probe)
    return target


def _holds(command: str) -> Callable[[Path], bool]:
    """Recognises a folder that ``command`` wrote (by its marker)."""
    return lambda path: is_run_folder(path, command)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap the paths ``a`` and ``b`` (Linux renameat2); False where not supported."""
    libc_name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                          ctypes.c_uint]
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """A SIGINT during the block takes effect after it (in the main thread; elsewhere a no-op).

    The handler is swapped rather than the signal masked: a process-directed signal may be
    delivered to any thread, but Python runs its handlers in the main thread only."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            if callable(previous):
                previous(signal.SIGINT, None)  # default_int_handler raises KeyboardInterrupt
            elif previous == signal.SIG_DFL:
                os.kill(os.getpid(), signal.SIGINT)
            elif previous is None:
                raise KeyboardInterrupt


def _move_into_place(tmp: Path, target: Path, option: str, command: str) -> None:
    state = _state(target, _holds(command))
    if state in ("file", "foreign", "other"):
        what = {"file": "a file", "foreign": "a folder of something else",
                "other": "another command's output"}[state]
        raise OutputError(option, target, f"changed during the run into {what}, which is not "
                          f"replaced; this run's results are in {tmp}")
    if state in ("missing", "empty"):
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, target)  # rename(2) replaces an empty folder
        return
    if _exchange(tmp, target):
        old = tmp  # the exchange leaves the replaced run at the temporary name
    else:
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}{OLD_INFIX}", dir=target.parent))
        os.replace(target, old)  # rename(2) replaces the empty folder just made
        os.replace(tmp, target)
    shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def output_folder(path: str | Path, option: str = "--out", *, command: str = "run"
                  ) -> Iterator[Path]:
    """Yield a fresh empty folder to write a run into; move it to ``path`` when the body
    completes (module docstring). ``command`` is recorded in the marker file."""
    target = prepare_output(path, option, command=command)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}{TMP_INFIX}", dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700; a result folder is an ordinary one
    keep_tmp = False
    try:
        yield tmp
        # no timestamp: the same run gives a byte-identical folder
        marker = {"tool": "slam-compare", "command": command}
        (tmp / MARKER).write_text(json.dumps(marker) + "\n", encoding="utf-8")
        with _sigint_held():
            try:
                _move_into_place(tmp, target, option, command)
            except OutputError:
                keep_tmp = True
                raise
    finally:
        if not keep_tmp and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
