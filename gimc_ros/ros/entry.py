"""The nodes' executables: a Ctrl-C or SIGTERM that comes while the node is still importing is
a clean stop (exit 0), not a traceback. No import here but the standard library's.

Loading rclpy's C extension takes most of a node's first second; a SIGINT then raised
KeyboardInterrupt inside it, which rpyutils re-raises as ImportError ("initialization failed"):
the node exited 1 (a clean-clone CI run, ``gimc up`` stopped 0.5 s after its start; reproduced:
1 of 25 SIGINTs 1.3-2.6 s after the start). :func:`run` stops at once instead (nothing is
running yet: no node, no DDS); a signal between the imports and
:func:`gimc_ros.ros.process.guard_signals` is recorded, and guard_signals, which takes over
before rclpy.init, then acts on it as on its own. Before :func:`run` installs its handler (the
interpreter's first tens of ms) a signal still ends the process by itself (-2, -15).
"""
from __future__ import annotations

import importlib
import os
import signal

EARLY: list = []  #: the signals that came after the imports, before guard_signals took over
_importing: list = []  #: the executable's name while its modules import


def _early(signum, frame) -> None:
    if _importing:
        os.write(1, f"{_importing[0]}: interrupted during start-up\n".encode())  # no buffered I/O in a handler
        os._exit(0)
    EARLY.append(signum)


def run(module: str, name: str, argv=None) -> int:
    """Import ``module`` with SIGINT/SIGTERM a clean exit (also when inherited as ignored, as
    guard_signals treats them), then run its ``main(argv)``."""
    old = {s: signal.signal(s, _early) for s in (signal.SIGINT, signal.SIGTERM)}
    _importing.append(name)
    try:
        main = importlib.import_module(module).main
    except BaseException:
        for s, h in old.items():  # a failed import: the signals as they were
            signal.signal(s, h)
        raise
    finally:
        _importing.clear()
    return main(argv)


def recorder(argv=None) -> int:
    """The ``recorder_node`` executable: :func:`gimc_ros.ros.recorder.main`, as :func:`run`."""
    return run("gimc_ros.ros.recorder", "recorder_node", argv)
