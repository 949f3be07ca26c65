"""mms-twin: a MuJoCo digital twin of a four-motor servomechanism with contact backlash.

Rooms, with dependencies pointing one way only::

    control/  pure numpy controllers (never imports MuJoCo)
    plant/    gear-train geometry -> MJCF, the MuJoCo twin, the lumped model
    io/       trace buffers, result files, Rerun sink, reports
    run/      scenario schema, references, the closed loop, faults
    cli.py    the ``mms-twin`` command
"""

__version__ = "0.1.0"

MOTOR_NAMES: tuple[str, ...] = ("motor1", "motor2", "motor3", "motor4")
LOAD_NAME: str = "load"
