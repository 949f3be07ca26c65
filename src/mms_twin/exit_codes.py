"""The exit codes of ``mms-twin`` (docs/contracts.md, "Exit codes"): the one place they are defined.

Every command, the runner and the top-level handler of :mod:`mms_twin.cli` use :class:`ExitCode`;
no other module spells a code as a number.

SIGTERM is turned into :class:`Terminated`, a :class:`KeyboardInterrupt`, by
:func:`terminate_on_sigterm`, so a run stopped by ``kill`` keeps its partial results exactly like
one stopped by Ctrl-C, and ends with 143 instead of 130.
"""

from __future__ import annotations

import enum
import signal
from typing import Any

__all__ = ["ExitCode", "InvalidInput", "Terminated", "interrupt_code", "terminate_on_sigterm"]


class ExitCode(enum.IntEnum):
    """Exit status of a command.

    Attributes
    ----------
    OK
        0: done; results complete.
    CHECK_FAILED
        1: ``--check`` only: the envelope or a ``[check]`` bound was violated (or a bound had no
        data to judge).
    INVALID
        2: invalid input or environment (one line naming the file, the field and what was
        expected); also a run whose results are complete but whose recording or live stream
        failed (``summary.json``'s ``sink_errors`` says which and why).
    DIVERGED
        3: the simulation diverged; what was recorded until then is kept.
    INTERNAL
        4: an unexpected error inside mms-twin (please report it); traceback under ``--debug``.
    INTERRUPTED
        130: stopped by SIGINT (Ctrl-C); partial results kept, marked ``interrupted``.
    TERMINATED
        143: stopped by SIGTERM; partial results kept, marked ``interrupted``.
    """

    OK = 0
    CHECK_FAILED = 1
    INVALID = 2
    DIVERGED = 3
    INTERNAL = 4
    INTERRUPTED = 130
    TERMINATED = 143


class InvalidInput(Exception):
    """Invalid input or environment found outside the scenario schema (an option, a scheduler
    address); ``str(err)`` is the one line shown, and the command exits with 2."""


class Terminated(KeyboardInterrupt):
    """Raised in the main thread on SIGTERM (see :func:`terminate_on_sigterm`).

    A :class:`KeyboardInterrupt`, so everything that keeps partial results on Ctrl-C does the
    same on SIGTERM; :func:`interrupt_code` tells the two apart.
    """

    signal_name = "SIGTERM"


def interrupt_code(exc: BaseException) -> ExitCode:
    """143 for :class:`Terminated`, 130 for any other :class:`KeyboardInterrupt`."""
    return ExitCode.TERMINATED if isinstance(exc, Terminated) else ExitCode.INTERRUPTED


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated()


def terminate_on_sigterm() -> Any:
    """Make SIGTERM raise :class:`Terminated` in the main thread (no-op elsewhere).

    Returns the previous handler, for ``signal.signal(signal.SIGTERM, previous)`` afterwards
    (``None`` when nothing was changed).
    """
    try:
        return signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread: leave the default handler
        return None
