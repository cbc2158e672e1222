"""MIMO laws of the two-link arm: one discrete controller from the joint errors to the voltages.

A controller file of kind ``mimo`` holds one :class:`DiscreteSS` ``K`` with
two inputs (the joint angle errors ``e = q* - q`` in rad) and two outputs (the
command voltages in V), the voltage limit, and the design's provenance. Two
laws ship: ``h2`` (the committed reduced-order H2 design,
``hilbench design h2``) and ``pid2`` (a decentralized PID per joint, the
"classical control scheme" the H2 paper compares against).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from scipy.linalg import block_diag

from bench.design.discrete import DiscreteSS, Stepper
from protocols.errors import ConfigError

MIMO_LAWS = ("h2", "pid2")
#: The committed H2 design (``hilbench design h2 --out bench/data/h2.json``).
H2_FILE = "h2.json"
DEFAULT_LIMIT_V = 100.0


@dataclass(frozen=True)
class MimoSpec:
    """A designed MIMO controller: ``u = K(e)``, clamped to ``+-limit_v``."""

    name: str
    k: DiscreteSS
    limit_v: float = DEFAULT_LIMIT_V
    provenance: dict[str, Any] = field(default_factory=dict)
    #: Hold the state while the output is clamped (anti-windup of the PID's
    #: integrators). Off for the H2 controller: its states are an observer of
    #: the plant, and a frozen observer is a wrong one.
    freeze_when_limited: bool = False
    #: The second degree of freedom: ``r_f = F(r)``, 2x2 with unit DC gain, and
    #: the loop is fed ``e = r_f - q`` (None: ``e = r - q``). See
    #: ``bench.design.h2.reference_filter``.
    reference_filter: DiscreteSS | None = None

    @property
    def ts_s(self) -> float:
        """Sample time (s)."""
        return self.k.ts_s

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        out = {"kind": "mimo", "name": self.name, "ts_s": self.ts_s, "k": self.k.to_dict(),
               "limit_v": self.limit_v, "freeze_when_limited": self.freeze_when_limited,
               "provenance": self.provenance}
        if self.reference_filter is not None:
            out["reference_filter"] = self.reference_filter.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MimoSpec:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ConfigError
            Not a two-input, two-output ``mimo`` controller.
        """
        try:
            if data.get("kind") != "mimo":
                raise ValueError(f"kind {data.get('kind')!r} is not 'mimo'")
            k = DiscreteSS.from_dict(data["k"])
            if k.b.shape[1] != 2 or k.c.shape[0] != 2:
                raise ValueError(f"K is {k.c.shape[0]}x{k.b.shape[1]}, not 2x2")
            limit = float(data.get("limit_v", DEFAULT_LIMIT_V))
            if not (math.isfinite(limit) and limit > 0):
                raise ValueError(f"limit_v {limit} must be positive")
            f = data.get("reference_filter")
            rf = None if f is None else DiscreteSS.from_dict(f)
            if rf is not None:
                if rf.b.shape[1] != 2 or rf.c.shape[0] != 2:
                    raise ValueError(f"reference_filter is {rf.c.shape[0]}x{rf.b.shape[1]}, "
                                     "not 2x2")
                if not math.isclose(rf.ts_s, k.ts_s, rel_tol=1e-9):
                    raise ValueError(f"reference_filter ts_s {rf.ts_s} is not K's {k.ts_s}")
            return cls(str(data["name"]), k, limit, dict(data.get("provenance", {})),
                       bool(data.get("freeze_when_limited", False)), rf)
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ConfigError(f"bad MIMO controller description: {err}") from err

    def save(self, path: Path) -> None:
        """Write as JSON."""
        path.write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: Path) -> MimoSpec:
        """Read a controller file."""
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(f"cannot read controller file {path}: {err}") from err


class MimoLaw:
    """Runs a :class:`MimoSpec` one cycle at a time.

    The output is clamped to the voltage limit; with
    ``spec.freeze_when_limited`` the state is not advanced while clamped
    (anti-windup by conditional integration, as the cascade laws do).
    """

    def __init__(self, spec: MimoSpec) -> None:
        self.spec = spec
        self._k = Stepper(spec.k)
        self._f = None if spec.reference_filter is None else Stepper(spec.reference_filter)
        self.limited = False

    def reference(self, r_rad: tuple[float, float]) -> tuple[float, float]:
        """The reference the loop follows this cycle: ``F(r)`` with a reference
        filter, ``r`` itself without (call once per cycle, before :meth:`update`)."""
        if self._f is None:
            return r_rad
        rf = self._f.step(np.asarray(r_rad, float))
        return float(rf[0]), float(rf[1])

    def update(self, e_rad: tuple[float, float]) -> tuple[float, float]:
        """Command voltages (V) for the joint errors ``e_rad`` (rad) of this cycle."""
        k = self._k
        before = k.x
        u = k.step(np.asarray(e_rad, float))
        lim = self.spec.limit_v
        u1, u2 = (max(-lim, min(lim, float(v))) for v in u)
        self.limited = (u1, u2) != (float(u[0]), float(u[1]))
        if self.limited and self.spec.freeze_when_limited:
            k.x = before
        return u1, u2


@dataclass(frozen=True)
class PidGains:
    """One joint's PID: ``u = kp e + ki / s e + kd s / (tf s + 1) e``.

    Units: kp V/rad, ki V/(rad s), kd V s/rad, tf_s s.
    """

    kp: float
    ki: float
    kd: float
    tf_s: float


#: Per-joint gains, tuned on the bench arm for the 30 -> 60 deg step (docs/two-link.md).
DEFAULT_PID = (PidGains(kp=600.0, ki=600.0, kd=25.0, tf_s=0.005),
               PidGains(kp=300.0, ki=300.0, kd=8.0, tf_s=0.005))


def pid2_spec(ts_s: float, gains: tuple[PidGains, PidGains] = DEFAULT_PID,
              limit_v: float = DEFAULT_LIMIT_V) -> MimoSpec:
    """The decentralized PID (one per joint, no coupling), discretized by ZOH."""
    import control

    blocks = []
    for g in gains:
        s = control.tf("s")
        blocks.append(control.ss(g.kp + g.ki / s + g.kd * s / (g.tf_s * s + 1)))
    a = block_diag(*(np.asarray(b.A) for b in blocks))
    b = block_diag(*(np.asarray(x.B) for x in blocks))
    c = block_diag(*(np.asarray(x.C) for x in blocks))
    d = block_diag(*(np.asarray(x.D) for x in blocks))
    k = DiscreteSS.from_continuous_zoh(control.ss(a, b, c, d), ts_s)
    provenance = {"method": "decentralized PID per joint, derivative filtered, ZOH",
                  "gains": [g.__dict__ for g in gains], "ts_s": ts_s}
    return MimoSpec("pid2", k, limit_v, provenance, freeze_when_limited=True)


def committed_h2() -> MimoSpec:
    """The committed H2 controller.

    Raises
    ------
    ConfigError
        If the file is missing or unreadable.
    """
    try:
        text = resources.files("bench").joinpath("data", H2_FILE).read_text()
        return MimoSpec.from_dict(json.loads(text))
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"committed H2 design bench/data/{H2_FILE} unreadable: {err}") from err


def build_mimo(law: str, ts_s: float) -> MimoSpec:
    """A shipped MIMO law at cycle time ``ts_s`` (s).

    Raises
    ------
    ConfigError
        Unknown law, or the committed H2 design is for another cycle time.
    """
    if law == "pid2":
        return pid2_spec(ts_s)
    if law == "h2":
        spec = committed_h2()
        if not math.isclose(spec.ts_s, ts_s, rel_tol=1e-9):
            raise ConfigError(f"the committed H2 design is for a {spec.ts_s * 1e6:g} us cycle, "
                              f"not {ts_s * 1e6:g} us; run `hilbench design h2 --ts-us "
                              f"{ts_s * 1e6:g}` and pass --controller")
        return spec
    raise ConfigError(f"unknown two-link law {law!r}; choose one of {', '.join(MIMO_LAWS)}")


def h2_spec(design: Any) -> MimoSpec:
    """The controller file of an :class:`bench.design.h2.H2Design`."""
    limit = min(j.limit_v for j in design.params.joints)
    return MimoSpec("h2", design.discrete, limit, design.provenance(),
                    reference_filter=design.reference_filter)
