"""Which SUMO API a simulation drives — the one place that decides (``Simulation`` asks it at start).

``libsumo`` (default): SUMO in this process, no socket, the fastest. ``traci``: a ``sumo`` server process driven
over TraCI's socket (what sumo-rl's ``LIBSUMO_AS_TRACI`` unset gives); the same numbers, as TraCI sends doubles
as doubles. ``gui``: TraCI to ``sumo-gui``, to watch a run; it needs a display. Both TraCI backends still run
one simulation per process here (``traci``'s default connection), as the run loop and the env expect.
"""
from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from types import ModuleType

BACKENDS = ("libsumo", "traci", "gui")

#: sumo-gui options: start stepping at once and close when TraCI closes (sumo-rl passes the same)
GUI_ARGS = ("--start", "--quit-on-end")

#: how often and how long TraCI tries to connect to a server that is still loading (``_connect``)
CONNECT_EVERY_S, CONNECT_TIMEOUT_S = 0.02, 60.0


class BackendError(ValueError):
    """A backend that cannot run here (an unknown name, ``gui`` without a display); said before SUMO starts."""


def check_backend(backend: str) -> None:
    """Refuse a backend that cannot start, before anything is started or written."""
    if backend not in BACKENDS:
        raise BackendError(f"SUMO backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if backend == "gui" and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        raise BackendError("sumo-gui needs a display and DISPLAY is unset (ssh -X, a desktop session, xvfb-run); "
                           "libsumo and TraCI run without one")


def api(backend: str) -> ModuleType:
    """The module that drives SUMO for ``backend``: ``libsumo`` or ``traci``."""
    check_backend(backend)
    if backend == "libsumo":
        import libsumo
        return libsumo
    import traci
    traci.setLegacyGetLeader(False)   # no leader: ("", -1) as libsumo gives, not None
    return traci


def command(backend: str, args: list[str]) -> list[str]:
    """SUMO's command line on ``backend``: its binary (``sumo``, ``sumo-gui``; libsumo takes the name only), then
    ``args``."""
    if backend == "libsumo":
        return ["sumo", *args]
    from sumolib import checkBinary
    return [checkBinary("sumo-gui" if backend == "gui" else "sumo"), *args, *(GUI_ARGS if backend == "gui" else ())]


def start_sumo(backend: str, cmd: list[str]) -> None:
    """Start SUMO's command line ``cmd`` (``command``) on ``backend``'s API.

    TraCI is given a free port of its own: on its own choice, a SUMO that quit before it listened (an option it
    cannot parse) was started again on another port, 61 times (62 s, its reason 61 times in the error line).
    TraCI's first connect comes before the server listens; it is tried again every ``CONNECT_EVERY_S`` (``_connect``).
    The server is started here, not by ``traci.start``, so that a start that fails or is interrupted before it
    connects (Ctrl-C or a notebook's interrupt in a gym env's ``reset``) ends it: ``traci.start`` left it
    listening for ever, past the Python process's exit and deaf to SIGTERM. It runs in a process group of its own:
    a terminal's Ctrl-C (or a sweep's stop, sent to a run's group) killed it while it loaded the net, and the run
    stopped as "SUMO failed to start" (exit 1) instead of an interrupted run; this process ends it (above, or by
    closing the connection, on which it quits)."""
    sumo = api(backend)
    if backend == "libsumo":
        sumo.start(cmd)
        return
    from sumolib.miscutils import getFreeSocketPort
    if sumo.connection.has("default"):   # a superseded simulation's: a start replaces it, as libsumo's does
        sumo.close()
    port = getFreeSocketPort()
    server = subprocess.Popen([*cmd, "--remote-port", str(port)], process_group=0)
    try:
        try:
            _connect(sumo, port, server)
        except sumo.TraCIException as exc:     # it quit before it listened: its reason is on its stderr
            raise sumo.FatalTraCIError(f"Could not connect ({exc}).") from exc
    except BaseException:
        server.kill()                        # SIGKILL: a server waiting for its client defers SIGTERM for ever
        server.wait()
        raise


def _connect(sumo: ModuleType, port: int, server: subprocess.Popen) -> None:
    """Connect TraCI's default connection to ``server`` once it listens, for as long as ``traci.init`` would try
    (60 s, for a large net to load). ``traci.init`` tried every second: ~1 s added to every start (every gym
    ``reset``), and its " Retrying in 1 seconds" printed on stdout each time (the only line an env loop printed)."""
    with contextlib.redirect_stdout(io.StringIO()):    # TraCI's retry lines
        sumo.connect(port, numRetries=int(CONNECT_TIMEOUT_S / CONNECT_EVERY_S), proc=server,
                     waitBetweenRetries=CONNECT_EVERY_S, label="default")
    sumo.switch("default")


def close_if_current(connection: object) -> None:
    """Close a TraCI ``connection`` (its server quits) unless a ``close`` or a newer start has let go of it: a
    ``Simulation`` collected without ``close()`` (a gym env dropped unclosed) left its ``sumo`` server running
    until the process ended."""
    import traci
    if traci.connection.has("default") and traci.getConnection("default") is connection:
        traci.close()
