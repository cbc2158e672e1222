"""Run-time control laws of the cascade (Figs 5, 6 of the H-inf paper).

Signals are referred to the motor side, as in the paper: the reference ``r``
and the arm position ``N theta_a`` in rad at the motor shaft, motor velocity
``w_m`` in rad/s, torque in Nm.

Cascade, per cycle (Fig. 6)::

    [r', w_ff, tau_ff] = FF(r)                      (1-DoF: r' = r, w_ff = tau_ff = 0)
    w_ref = C_p(r' - N theta_a) + w_ff
    tau   = tau_ff + C_v(w_ref - w_m)  [ - F_a * N * acc_a ]

The motor velocity is the backward difference of the motor encoder over one
cycle; arm acceleration (with acceleration feedback) the second difference of
the arm encoder.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from bench.design.discrete import DiscreteSS, Stepper
from protocols.errors import ConfigError


@dataclass(frozen=True)
class ControllerSpec:
    """A designed controller: discrete C_p, C_v, optional feedforward and AFB gain.

    This is what controller files hold (JSON), with the design's provenance.
    """

    name: str
    cp: DiscreteSS
    cv: DiscreteSS
    ff: DiscreteSS | None = None
    afb_gain: float = 0.0
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def ts_s(self) -> float:
        """Sample time (s)."""
        return self.cv.ts_s

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "name": self.name,
            "ts_s": self.ts_s,
            "cp": self.cp.to_dict(),
            "cv": self.cv.to_dict(),
            "ff": self.ff.to_dict() if self.ff else None,
            "afb_gain": self.afb_gain,
            "provenance": self.provenance,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ControllerSpec:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                name=str(data["name"]),
                cp=DiscreteSS.from_dict(data["cp"]),
                cv=DiscreteSS.from_dict(data["cv"]),
                ff=DiscreteSS.from_dict(data["ff"]) if data.get("ff") else None,
                afb_gain=float(data.get("afb_gain", 0.0)),
                provenance=dict(data.get("provenance", {})),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"bad controller description: {err}") from err

    def save(self, path: Path) -> None:
        """Write as JSON."""
        path.write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: Path) -> ControllerSpec:
        """Read a controller file."""
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(f"cannot read controller file {path}: {err}") from err


class Law(Protocol):
    """What the master runs each cycle."""

    r_arm: float

    def update(
        self, t_s: float, r: float, n_theta_a: float, w_m: float, n_acc_a: float = 0.0
    ) -> float:
        """Torque command (Nm) for this cycle."""
        ...


class ChirpExcitation:
    """Open-loop identification: an exponential torque chirp, no feedback.

    The frequency rises exponentially, so every octave gets the same time and
    the low modes are excited as well as the high ones.

    Parameters
    ----------
    amplitude_nm : torque amplitude (Nm)
    f0_hz, f1_hz : start and end frequency (Hz)
    duration_s : sweep time (s); the torque is zero afterwards
    """

    def __init__(self, amplitude_nm: float = 0.3, f0_hz: float = 2.0, f1_hz: float = 150.0,
                 duration_s: float = 2.0) -> None:
        if duration_s <= 0 or f1_hz <= f0_hz or f0_hz <= 0:
            raise ValueError("chirp needs 0 < f0 < f1 and a positive duration")
        self.amplitude_nm = amplitude_nm
        self.f0_hz, self.f1_hz, self.duration_s = f0_hz, f1_hz, duration_s
        self.r_arm = 0.0

    def update(
        self, t_s: float, r: float, n_theta_a: float, w_m: float, n_acc_a: float = 0.0
    ) -> float:
        """The chirp's torque at ``t_s`` (Nm); measurements are ignored."""
        if t_s >= self.duration_s:
            return 0.0
        rate = math.log(self.f1_hz / self.f0_hz) / self.duration_s
        phase = 2.0 * math.pi * self.f0_hz * (math.exp(rate * t_s) - 1.0) / rate
        return self.amplitude_nm * math.sin(phase)


class CascadeLaw:
    """The cascade of a :class:`ControllerSpec`, one call per cycle.

    Parameters
    ----------
    spec : ControllerSpec
    max_torque_nm : float
        The command is clamped to +-this (Nm), and the velocity controller's
        state is not advanced while clamped (anti-windup by conditional
        integration).
    """

    def __init__(self, spec: ControllerSpec, max_torque_nm: float) -> None:
        self.spec = spec
        self.max_torque_nm = max_torque_nm
        for part in (spec.cp, spec.cv, spec.ff):
            if part is not None and (part.b.shape[1] if part.a.shape[0] else part.d.shape[1]) != 1:
                raise ConfigError(f"controller {spec.name!r}: every part takes one input")
        if spec.cp.d.shape[0] != 1 or spec.cv.d.shape[0] != 1:
            raise ConfigError(f"controller {spec.name!r}: C_p and C_v give one output each")
        if spec.ff is not None and spec.ff.d.shape[0] != 3:
            raise ConfigError(f"controller {spec.name!r}: the feedforward gives r', w_ff, tau_ff")
        self._cp = Stepper(spec.cp)
        self._cv = Stepper(spec.cv)
        self._ff = Stepper(spec.ff) if spec.ff else None
        self._afb_gain = spec.afb_gain
        self.r_arm = 0.0
        self.w_ref = 0.0
        self.tau_ff = 0.0

    def update(
        self, t_s: float, r: float, n_theta_a: float, w_m: float, n_acc_a: float = 0.0
    ) -> float:
        """Torque command (Nm) for this cycle.

        Parameters
        ----------
        t_s : time since enable (s)
        r : reference (rad, motor side)
        n_theta_a : measured arm position times N (rad, motor side)
        w_m : measured motor velocity (rad/s)
        n_acc_a : measured arm acceleration times N (rad/s^2), for AFB
        """
        # Floats throughout (the steppers' products are the same as with arrays).
        if self._ff is not None:
            r_arm, w_ff, tau_ff = self._ff.step_outputs(r)
        else:
            r_arm, w_ff, tau_ff = r, 0.0, 0.0
        w_ref = self._cp.step_scalar(r_arm - n_theta_a) + w_ff
        cv = self._cv
        tau = tau_ff + cv.step_scalar(w_ref - w_m) - self._afb_gain * n_acc_a
        limit = self.max_torque_nm
        clamped = max(-limit, min(limit, tau))
        if clamped != tau:
            cv.undo()
        self.r_arm, self.w_ref, self.tau_ff = float(r_arm), w_ref, float(tau_ff)
        return clamped
