"""A run owns its output folder: staged beside the target, moved into place as a whole.

:func:`claim_output_dir` is how ``run`` and ``compare`` write results (docs/contracts.md,
"The command line"):

1. Before anything is simulated it checks the target and takes a lock, so a bad ``--out`` (a
   file, an unwritable place, a folder that is not a run's) fails at once with one line, and a
   second run aimed at the same folder is refused while the first one runs.
2. The run writes every file into a fresh hidden folder beside the target
   (``.<name>.<random>.partial``), never into the target itself.
3. On success (which includes a diverged or interrupted run: its partial results are results) the
   staging folder replaces the target in one rename; nothing of an earlier run survives and
   nothing of a half run shows. On an exception the staging folder is removed.

Policy for a target that already holds an earlier run (a ``summary.json`` or
``comparison.json``): refused with exit 2 unless ``force`` (``--force``), which replaces it as a
whole. A non-empty folder that holds no run is never replaced, with or without ``force``: it may
be the user's own files. A SIGKILLed run can leave its hidden staging folder and lock behind; the
next run takes over a lock whose process is gone.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["RUN_MARKERS", "OutputDirError", "claim_output_dir", "holds_a_run"]

RUN_MARKERS = ("summary.json", "comparison.json")
"""Files whose presence says a folder holds an earlier run (or comparison)."""


class OutputDirError(OSError):
    """The output folder cannot be used; ``str(err)`` is the one line shown to the user."""


def holds_a_run(path: Path) -> bool:
    """Whether the folder ``path`` holds an earlier run or comparison."""
    return any((path / marker).exists() for marker in RUN_MARKERS)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return False
    return True


@contextlib.contextmanager
def _lock(lock_path: Path, target: Path, option: str) -> Iterator[None]:
    """An exclusive lock file holding our pid; a lock whose process is gone is taken over."""
    for _ in range(2):
        try:
            fd = os.open(lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(lock_path.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid and _pid_alive(pid):  # our own pid too: a second claim in this process
                raise OutputDirError(
                    f"{option}: {target}: another run (pid {pid}) is writing to this folder; wait "
                    f"for it or choose another {option}"
                ) from None
            lock_path.unlink(missing_ok=True)  # stale: its run is gone
            continue
        except OSError as err:
            raise OutputDirError(f"{option}: {target}: cannot write here ({err.strerror})") from None
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{os.getpid()}\n")
        break
    else:
        raise OutputDirError(f"{option}: {target}: cannot take the lock {lock_path}")
    try:
        yield
    finally:
        lock_path.unlink(missing_ok=True)


def _check_target(target: Path, *, force: bool, option: str) -> None:
    if target.exists() and not target.is_dir():
        raise OutputDirError(f"{option}: {target} is a file, expected a folder for the results")
    if target.is_dir() and any(target.iterdir()):
        if not holds_a_run(target):
            raise OutputDirError(
                f"{option}: {target} is not empty and holds no earlier run; refusing to replace "
                f"it, choose an empty or new folder"
            )
        if not force:
            raise OutputDirError(
                f"{option}: {target} holds an earlier run; pass --force to replace it, or choose "
                f"another {option}"
            )


def _commit(staging: Path, target: Path, *, force: bool, option: str) -> None:
    """Move ``staging`` onto ``target`` in one rename (the old run aside first, then removed)."""
    if target.is_dir() and not any(target.iterdir()):
        target.rmdir()
    if not target.exists():
        os.rename(staging, target)
        return
    _check_target(target, force=force, option=option)  # someone wrote it meanwhile
    old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".replaced"))
    old.rmdir()
    os.rename(target, old)
    os.rename(staging, target)
    shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def claim_output_dir(target: str | os.PathLike[str], *, force: bool = False,
                     option: str = "--out") -> Iterator[Path]:
    """Own ``target`` for one run: yield a fresh staging folder, move it onto ``target`` at the end.

    Parameters
    ----------
    target : path-like
        The folder the results end up in; its parents are created.
    force : bool, optional
        Replace a target that holds an earlier run (default: refuse).
    option : str, optional
        The option named in error messages (``--out``).

    Yields
    ------
    Path
        The staging folder to write every result file into.

    Raises
    ------
    OutputDirError
        Before the caller runs anything: the target is a file, holds an earlier run (without
        ``force``), is a non-empty folder holding no run, is locked by another live run, or its
        parent is not writable. At the end: the staging folder could not be moved into place
        (the error names where the results are kept).
    """
    target = Path(os.path.abspath(target))  # "." and "runs/.." get a real name and parent
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputDirError(f"{option}: cannot create {target.parent} ({err.strerror})") from None
    _check_target(target, force=force, option=option)
    lock_path = target.parent / f".{target.name}.lock"
    with _lock(lock_path, target, option):
        _check_target(target, force=force, option=option)  # again: a run may have just finished
        try:
            staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".partial"))
        except OSError as err:
            raise OutputDirError(f"{option}: {target}: cannot write here ({err.strerror})") from None
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(staging, 0o777 & ~umask)  # mkdtemp makes it private; results get the usual mode
        try:
            yield staging
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        try:
            _commit(staging, target, force=force, option=option)
        except OutputDirError as err:
            raise OutputDirError(f"{err}; this run's results are kept in {staging}") from None
        except OSError as err:
            raise OutputDirError(
                f"{option}: cannot move the results into {target} ({err.strerror}); they are "
                f"kept in {staging}"
            ) from None
