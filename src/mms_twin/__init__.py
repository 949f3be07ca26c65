"""mms-twin: a MuJoCo digital twin of a four-motor servomechanism with contact backlash.

Rooms, with dependencies pointing one way only (``control`` and ``plant`` -> ``io`` -> ``run``
-> ``cli``)::

    control/  pure numpy controllers, their registry and tick cost (never imports MuJoCo)
    plant/    gear-train geometry -> MJCF, the MuJoCo twin, the lumped model, identification
    io/       the trace schema and buffer, metrics, result files, Rerun sink, comparison report
    run/      scenario schema and overrides, references, faults, the closed loop, runner,
              compare, bench
    data/     package data read through importlib.resources: the default rig's identified
              parameters and the default scenario
    cli.py    the ``mms-twin`` command

The method is in docs/method.md, the plant in docs/plant.md, the stable contracts (file names,
CLI, summary keys, exit codes) in docs/contracts.md.
"""

__version__ = "0.1.0"

MOTOR_NAMES: tuple[str, ...] = ("motor1", "motor2", "motor3", "motor4")
LOAD_NAME: str = "load"
