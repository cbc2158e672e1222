"""The bus configuration every process shares, and the flags that set it.

Precedence: command-line flags > environment (``HILBENCH_INTERFACE``,
``HILBENCH_CHANNEL``, ``HILBENCH_BITRATE``, ``HILBENCH_FD`` = 1 / 0,
``HILBENCH_DATA_BITRATE``) > built-in defaults (the embedded bus, CAN FD at
1 Mbit/s nominal and 5 Mbit/s data rate). There is no implicit configuration
file.

Why CAN FD by default: the bench's cycle is the paper's 250 us, and on
classic CAN at 1 Mbit/s even the least a cycle can carry (SYNC, the target
torque, both encoder counts) takes 221-265 us of wire time, 88-106 % of the
cycle before any statusword, SDO or heartbeat; no mapping fits. With bit
rate switching the same frames cost less than half (README "Bus budget").
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from typing import Any

import can

from protocols.errors import BusError, ConfigError

DEFAULT_INTERFACE = "hilbench"
DEFAULT_CHANNEL = "hb0"
DEFAULT_BITRATE = 1_000_000
DEFAULT_FD = True
DEFAULT_DATA_BITRATE = 5_000_000


@dataclass(frozen=True)
class BusConfig:
    """How to open the CAN bus (python-can).

    Attributes
    ----------
    interface : python-can interface name ("hilbench" = the embedded bus, "socketcan", ...)
    channel : channel name ("hb0", "vcan0", "can0", ...)
    bitrate : nominal bit rate (bit/s)
    fd : CAN FD, with bit rate switching (False: classic CAN)
    data_bitrate : CAN FD data phase bit rate (bit/s)
    """

    interface: str = DEFAULT_INTERFACE
    channel: str = DEFAULT_CHANNEL
    bitrate: int = DEFAULT_BITRATE
    fd: bool = DEFAULT_FD
    data_bitrate: int = DEFAULT_DATA_BITRATE

    def __post_init__(self) -> None:
        if self.bitrate <= 0 or self.data_bitrate <= 0:
            raise ConfigError(f"bit rates must be positive: {self.bitrate}, {self.data_bitrate}")
        if not self.interface or not self.channel:
            raise ConfigError("interface and channel must not be empty")

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :class:`can.Bus`."""
        kw: dict[str, Any] = {"interface": self.interface, "channel": self.channel, "fd": self.fd}
        if self.interface != "socketcan":
            # socketcan takes its bit rate from the kernel (ip link).
            kw["bitrate"] = self.bitrate
            if self.fd:
                kw["data_bitrate"] = self.data_bitrate
        return kw

    def open(self, **extra: Any) -> can.BusABC:
        """Open the bus.

        Raises
        ------
        BusError
            If python-can cannot open it.
        """
        try:
            return can.Bus(**(self.kwargs() | extra))
        except (can.CanError, OSError, ValueError, ImportError) as err:
            raise BusError(f"cannot open {self.interface} bus {self.channel!r}: {err}") from err

    def to_args(self) -> list[str]:
        """Flags that reproduce this config in a child process."""
        args = ["--interface", self.interface, "--channel", self.channel,
                "--bitrate", str(self.bitrate)]
        if self.fd:
            args += ["--fd", "--data-bitrate", str(self.data_bitrate)]
        else:
            args.append("--no-fd")
        return args


def timing_slack() -> float:
    """How much slower than a quiet developer machine this one may be.

    Wall-clock bounds (process start-up, shutdown, jitter tolerances of
    real-time checks) are multiplied by it: 10 inside the vcan VM
    (``VCAN_VM=1``, software emulation, Python about 20x slower), 2 on CI
    (``CI=true``, a shared machine), else 1. Lockstep results never depend on it.
    """
    if os.environ.get("VCAN_VM") == "1":
        return 10.0
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        return 2.0
    return 1.0


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The shared bus flags, for every command that opens a bus."""
    env = os.environ
    g = parser.add_argument_group("bus")
    g.add_argument("--interface", default=env.get("HILBENCH_INTERFACE", DEFAULT_INTERFACE),
                   help="python-can interface: hilbench (embedded, default), socketcan, ...")
    g.add_argument("--channel", default=env.get("HILBENCH_CHANNEL", DEFAULT_CHANNEL),
                   help="bus channel, e.g. hb0 (embedded), vcan0, can0 (default: %(default)s)")
    g.add_argument("--bitrate", type=int,
                   default=int(env.get("HILBENCH_BITRATE", DEFAULT_BITRATE)),
                   help="nominal bit rate in bit/s (default: %(default)s)")
    g.add_argument("--fd", action=argparse.BooleanOptionalAction,
                   default=env.get("HILBENCH_FD", "1" if DEFAULT_FD else "0") == "1",
                   help="CAN FD with bit rate switching (default); --no-fd for classic CAN, "
                   "e.g. a classic can0")
    g.add_argument("--data-bitrate", type=int,
                   default=int(env.get("HILBENCH_DATA_BITRATE", DEFAULT_DATA_BITRATE)),
                   help="CAN FD data bit rate in bit/s (default: %(default)s)")


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """The :class:`BusConfig` the shared flags describe."""
    return BusConfig(args.interface, args.channel, args.bitrate, args.fd, args.data_bitrate)
