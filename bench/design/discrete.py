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


#: ``numpy.dot`` of a matrix and a vector: the same BLAS call (gemv) as ``@`` for a
#: matrix of more than one row, at less than half of ``@``'s per-call cost for these
#: small controllers (a ufunc's dispatch). (``@`` of a 1 x 1 matrix is a dot product
#: instead, whose zero can have the other sign: see ``Stepper._gain``.)
_dot = np.dot


class Stepper:
    """Runs a :class:`DiscreteSS` one sample at a time.

    The state update and the output are one product with the stacked matrix
    ``[[A, B], [C, D]]``: at the sizes of these controllers, numpy's per-call
    overhead dominates, so one call per sample instead of four matters.

    :meth:`step` takes and returns arrays; :meth:`step_scalar` and
    :meth:`step_outputs` are the same product for a single input, with floats in
    and out and no copy of the state: the product's result is the next sample's
    stacked vector (the state, then the input's slot), so only the input is
    written per sample. Both give the same bits as :meth:`step`.
    """

    def __init__(self, sys: DiscreteSS) -> None:
        self.sys = sys
        nx = sys.a.shape[0]
        self._nx = nx
        self._nu = sys.b.shape[1] if nx else sys.d.shape[1]
        self._ny = sys.d.shape[0]
        self._m = np.block([[sys.a, sys.b], [sys.c, sys.d]]) if nx else sys.d.copy()
        self._z = np.zeros(nx + self._nu)
        #: The stacked vector before the last scalar step (see :meth:`undo`).
        self._prev = self._z
        #: A pure gain (no state, one input, one output): ``@`` takes its product as
        #: a dot product summed from +0.0, which Python does as ``0.0 + gain * u``
        #: (the same bits, signed zeros included; tested).
        self._gain = float(self._m[0, 0]) if self._m.shape == (1, 1) else None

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

    def step_scalar(self, u: float) -> float:
        """:meth:`step` of a system with one input and one output, in floats."""
        if self._gain is not None:
            return 0.0 + self._gain * u
        z = self._z
        nx = self._nx
        z[nx] = u
        out = _dot(self._m, z)
        # out = [x', y]: y's slot takes the next input.
        self._prev, self._z = z, out
        return out.item(nx)

    def step_outputs(self, u: float) -> list[float]:
        """:meth:`step` of a system with one input, its outputs as floats."""
        z = self._z
        nx = self._nx
        z[nx] = u
        out = _dot(self._m, z)
        self._prev, self._z = z, out[: nx + 1]
        return out[nx:].tolist()

    def undo(self) -> None:
        """Take back the last :meth:`step_scalar` / :meth:`step_outputs`: the state is
        the one before it (as setting :attr:`x` to a copy taken before would)."""
        self._z = self._prev
