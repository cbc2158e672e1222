"""Discrete state-space controllers: design-time data and the run-time stepper."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # python-control is imported where a design is made, not to step one
    import control


@dataclass(frozen=True)
class DiscreteSS:
    """x[k+1] = A x[k] + B u[k],  y[k] = C x[k] + D u[k]; sample time ``ts_s``."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    ts_s: float

    @classmethod
    def from_continuous(cls, sys: control.StateSpace, ts_s: float) -> DiscreteSS:
        """Tustin (bilinear) discretization, as the paper does (section 5)."""
        import control

        sysd = control.c2d(sys, ts_s, method="tustin")
        return cls(
            np.atleast_2d(np.asarray(sysd.A, float)),
            np.atleast_2d(np.asarray(sysd.B, float)),
            np.atleast_2d(np.asarray(sysd.C, float)),
            np.atleast_2d(np.asarray(sysd.D, float)),
            ts_s,
        )

    @classmethod
    def from_continuous_zoh(cls, sys: control.StateSpace, ts_s: float) -> DiscreteSS:
        """Zero-order-hold equivalent (exact at the samples for inputs held per cycle)."""
        import control

        sysd = control.c2d(sys, ts_s, method="zoh")
        return cls(
            np.atleast_2d(np.asarray(sysd.A, float)),
            np.atleast_2d(np.asarray(sysd.B, float)),
            np.atleast_2d(np.asarray(sysd.C, float)),
            np.atleast_2d(np.asarray(sysd.D, float)),
            ts_s,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in "abcd"} | {"ts_s": self.ts_s}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DiscreteSS:
        """Inverse of :meth:`to_dict`."""
        d = np.atleast_2d(np.asarray(data["d"], float))
        ny, nu = d.shape
        nx = len(data["a"])
        a = np.asarray(data["a"], float).reshape(nx, nx)
        b = np.asarray(data["b"], float).reshape(nx, nu)
        c = np.asarray(data["c"], float).reshape(ny, nx)
        return cls(a, b, c, d, float(data["ts_s"]))


class Stepper:
    """Runs a :class:`DiscreteSS` one sample at a time.

    The state update and the output are one product with the stacked matrix
    ``[[A, B], [C, D]]``: at the sizes of these controllers, numpy's per-call
    overhead dominates, so one call per sample instead of four matters.
    """

    def __init__(self, sys: DiscreteSS) -> None:
        self.sys = sys
        nx = sys.a.shape[0]
        self._nx = nx
        self._m = np.block([[sys.a, sys.b], [sys.c, sys.d]]) if nx else sys.d.copy()
        self._z = np.zeros(nx + sys.b.shape[1])

    @property
    def x(self) -> np.ndarray:
        """The state (a copy)."""
        return self._z[: self._nx].copy()

    @x.setter
    def x(self, value: np.ndarray) -> None:
        self._z[: self._nx] = value

    def step(self, u: np.ndarray) -> np.ndarray:
        """Output for input ``u`` at this sample, then advance the state."""
        nx = self._nx
        z = self._z
        z[nx:] = u
        out = self._m @ z
        z[:nx] = out[:nx]
        return out[nx:]
