"""Owning, starting and asking a broker: the orchestrator's side.

- :class:`BrokerProcess`: a broker as a child process whose lifetime the
  caller owns (context manager).
- :func:`ensure_broker`: start a detached broker unless one serves the
  channel; what :class:`~bench.embedded_bus.interface.EmbeddedBus` calls.
- :func:`bus_stats`, :func:`reset_stats`, :func:`set_faults`,
  :func:`get_faults`, :func:`inject_error_frame`, :func:`bus_off`,
  :func:`bus_on`, :func:`stop_broker`: requests to a running broker over its
  socket, from any process.

All raise :class:`protocols.errors.BusError` when no broker answers.
"""

from __future__ import annotations

import contextlib
import os
import select
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType

from bench.lifeline import child_env
from protocols.errors import BusError

from . import framing as fr
from .broker import BrokerConfig, BrokerRunningError, default_data_path
from .faults import FaultConfig
from .stats import BusStats


def _argv(config: BrokerConfig, *extra: str) -> list[str]:
    return [sys.executable, "-m", "bench.embedded_bus", *config.to_argv(), *extra]


def _env() -> dict[str, str]:
    return child_env()  # this package; an owned broker dies with its owner


def _path(channel: str, runtime_dir: str | os.PathLike[str] | None) -> Path:
    return fr.socket_path(fr.runtime_dir(runtime_dir), channel)


class BrokerProcess:
    """A broker running as a child process of the caller.

    Parameters
    ----------
    config : BrokerConfig
        The bus to serve; ``idle_exit_s`` is usually ``None`` here, since the
        owner decides when the bus ends.
    startup_timeout_s : float
        How long :meth:`start` waits for the broker to listen (s).
    log_path : path, optional
        File for the broker's log; default: inherit this process's stderr.
    verbose : bool
        Log every client join / leave.

    Examples
    --------
    >>> with BrokerProcess(BrokerConfig(channel="hb0")) as broker:  # doctest: +SKIP
    ...     bus = can.Bus(interface="hilbench", channel="hb0")
    ...     ...
    ...     print(broker.stats().frames)
    """

    def __init__(
        self,
        config: BrokerConfig,
        startup_timeout_s: float = 10.0,
        log_path: str | os.PathLike[str] | None = None,
        verbose: bool = False,
    ) -> None:
        self.config = config
        self.socket_path = _path(config.channel, config.runtime_dir)
        self._startup_timeout_s = startup_timeout_s
        self._log_path = log_path
        self._verbose = verbose
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int:
        """Process id of the running broker."""
        if self._proc is None:
            raise BusError("broker not started")
        return self._proc.pid

    def start(self) -> BrokerProcess:
        """Start the broker and wait until it accepts connections.

        Raises
        ------
        BrokerRunningError
            If another broker already serves the channel.
        BusError
            If it fails to start in time.
        """
        if self._proc is not None:
            raise BusError("broker already started")
        extra = ["--ready", "--owned"] + (["--verbose"] if self._verbose else [])
        log = open(self._log_path, "ab") if self._log_path is not None else None  # noqa: SIM115
        try:
            proc = subprocess.Popen(
                _argv(self.config, *extra),
                env=_env(),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=log,
            )
        finally:
            if log is not None:
                log.close()
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], self._startup_timeout_s)
        line = proc.stdout.readline().decode(errors="replace").strip() if ready else ""
        if not line.startswith("ready"):
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            proc.wait()
            proc.stdout.close()
            if proc.returncode == 3 or "already serves" in line:
                raise BrokerRunningError(line.removeprefix("error ") or "broker already running")
            raise BusError(
                f"embedded bus broker for {self.config.channel!r} did not start"
                f" (exit code {proc.returncode}): {line.removeprefix('error ') or 'no answer'}"
            )
        self._proc = proc
        return self

    def exit_code(self) -> int | None:
        """The broker's exit code if it has exited on its own, else None."""
        return None if self._proc is None else self._proc.poll()

    def stop(self, timeout_s: float = 5.0) -> int:
        """Stop the broker (SIGTERM, then SIGKILL after ``timeout_s``); return its exit code.

        Clients still connected get a :class:`~protocols.errors.BusError` on
        their next send or receive.
        """
        proc, self._proc = self._proc, None
        if proc is None:
            return 0
        with contextlib.suppress(ProcessLookupError):
            proc.terminate()
        try:
            code = proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        return code

    def stats(self, since_cycle: int = 0) -> BusStats:
        """Statistics of this broker's bus (see :func:`bus_stats`)."""
        return bus_stats(self.config.channel, self.config.runtime_dir, since_cycle)

    def set_faults(self, faults: FaultConfig) -> None:
        """Replace the broker's fault config (see :func:`set_faults`)."""
        set_faults(self.config.channel, faults, self.config.runtime_dir)

    def __enter__(self) -> BrokerProcess:
        return self.start() if self._proc is None else self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


def ensure_broker(
    channel: str,
    runtime_dir: str | os.PathLike[str] | None = None,
    bitrate: int = 1_000_000,
    data_bitrate: int | None = None,
    idle_exit_s: float = 2.0,
    timeout_s: float = 10.0,
    data_path: str | None = None,
) -> None:
    """Make sure a broker serves ``channel``, starting a detached one if needed.

    Race-safe: when several processes call this at once, each starts a
    candidate; the one that takes the channel's lock serves, the others see
    it answer and exit. The broker started here is not a child of the caller
    (no zombie, survives the caller) and exits ``idle_exit_s`` after its last
    client left. ``data_path`` is the started broker's (``None``: its default,
    ``$HILBENCH_BUS_PATH`` or ``"socket"``).

    Raises
    ------
    BusError
        If no broker is serving within ``timeout_s``.
    """
    config = BrokerConfig(
        channel=channel,
        runtime_dir=None if runtime_dir is None else os.fspath(runtime_dir),
        bitrate=bitrate,
        data_bitrate=data_bitrate,
        idle_exit_s=idle_exit_s,
        data_path=data_path or default_data_path(),
    )
    try:
        proc = subprocess.run(
            _argv(config, "--daemon"),
            env=_env(),
            stdin=subprocess.DEVNULL,
            capture_output=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired as err:
        raise BusError(
            f"embedded bus broker for {channel!r} did not start in {timeout_s} s"
        ) from err
    if proc.returncode != 0:
        text = (proc.stderr or proc.stdout).decode(errors="replace").strip()
        raise BusError(f"embedded bus broker for {channel!r} failed to start: {text}")


def ping(channel: str, runtime_dir: str | os.PathLike[str] | None = None) -> int:
    """Pid of the broker serving ``channel``.

    Raises
    ------
    BusError
        If none answers.
    """
    reply, _ = fr.request(_path(channel, runtime_dir), {"op": "ping"}, timeout=2.0)
    return int(reply["pid"])


def bus_stats(
    channel: str,
    runtime_dir: str | os.PathLike[str] | None = None,
    since_cycle: int = 0,
    timeout_s: float = 10.0,
) -> BusStats:
    """Counters of the bus: totals, per COB-ID, per SYNC cycle.

    Parameters
    ----------
    channel : str
        Channel name.
    runtime_dir : path, optional
        Socket directory (see :func:`bench.embedded_bus.framing.runtime_dir`).
    since_cycle : int
        Return completed cycles from this index on (to poll incrementally).
    timeout_s : float
        Time allowed for the answer (s).
    """
    reply, payload = fr.request(
        _path(channel, runtime_dir), {"op": "stats", "since_cycle": since_cycle}, timeout_s
    )
    return BusStats.decode(reply, payload)


def reset_stats(channel: str, runtime_dir: str | os.PathLike[str] | None = None) -> None:
    """Zero all counters; the next SYNC starts cycle 0 again."""
    fr.request(_path(channel, runtime_dir), {"op": "reset_stats"})


def set_faults(
    channel: str, faults: FaultConfig, runtime_dir: str | os.PathLike[str] | None = None
) -> None:
    """Replace the broker's fault rules and reseed its generator.

    An empty :class:`FaultConfig` switches fault injection off.
    """
    fr.request(_path(channel, runtime_dir), {"op": "faults", "faults": faults.to_dict()})


def get_faults(channel: str, runtime_dir: str | os.PathLike[str] | None = None) -> FaultConfig:
    """The fault rules in force."""
    reply, _ = fr.request(_path(channel, runtime_dir), {"op": "get_faults"})
    return FaultConfig.from_dict(reply["faults"])


def inject_error_frame(
    channel: str, count: int = 1, runtime_dir: str | os.PathLike[str] | None = None
) -> None:
    """Put ``count`` error frames on the bus now."""
    fr.request(_path(channel, runtime_dir), {"op": "error_frame", "count": count})


def bus_off(
    channel: str,
    node: int | str,
    duration_s: float | None = None,
    runtime_dir: str | os.PathLike[str] | None = None,
) -> int:
    """Put one client bus-off: it can neither send nor receive.

    Parameters
    ----------
    node : int or str
        Client id, node name or pid of the target bus.
    duration_s : float, optional
        Recover automatically after this long (s); default: stay bus-off
        until :func:`bus_on`.

    Returns
    -------
    int
        The client id hit.
    """
    req = {"op": "bus_off", "node": node, "duration_s": duration_s}
    reply, _ = fr.request(_path(channel, runtime_dir), req)
    return int(reply["client"])


def bus_on(channel: str, node: int | str, runtime_dir: str | os.PathLike[str] | None = None) -> int:
    """End a client's bus-off; returns its client id."""
    reply, _ = fr.request(_path(channel, runtime_dir), {"op": "bus_on", "node": node})
    return int(reply["client"])


def stop_broker(
    channel: str, runtime_dir: str | os.PathLike[str] | None = None, wait_s: float = 5.0
) -> None:
    """Ask the broker of ``channel`` to exit and wait until its socket is gone."""
    path = _path(channel, runtime_dir)
    fr.request(path, {"op": "shutdown"})
    deadline = time.monotonic() + wait_s
    while path.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
