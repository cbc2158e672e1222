"""The controllers the bench ships, built from the paper's tables and the committed H-inf design."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

from bench.controller.laws import ControllerSpec
from bench.design.afb import DEFAULT_RD, afb_gain
from bench.design.discrete import DiscreteSS
from bench.design.feedforward import DEFAULT_WC_RAD_S, feedforward_system
from bench.design.models import TwoMassModel
from bench.design.names import LAWS
from bench.design.ppi import PpiGains, position_controller, velocity_controller
from drive_emulator.axis import TS_S
from drive_emulator.plant import Load, arm_params
from protocols.errors import ConfigError

#: The committed H-inf design (``hilbench design hinf --out bench/data/hinf.json``).
HINF_FILE = "hinf.json"


def build(law: str, ff_load: Load = Load.KG15, ts_s: float = TS_S) -> ControllerSpec:
    """Build a shipped law.

    Parameters
    ----------
    law : "ppi" (1-DoF P-PI, Fig. 5), "2dof-ppi" (P-PI with the co-prime
        feedforward, Fig. 6), "ppi-afb" (2-DoF P-PI with acceleration
        feedback, Fig. 19), "hinf" (2-DoF with the committed H-inf K1, K2,
        eqs 35-36), "hinf-afb" (the same with acceleration feedback)
    ff_load : the load case the feedforward's two-mass model and the
        acceleration feedback gain are built for (the paper keeps the 15 kg
        model for every load)
    ts_s : sample time (s); the controllers are discretized by Tustin
    """
    if law not in LAWS:
        raise ValueError(f"unknown law {law!r}; choose one of {', '.join(LAWS)}")
    if law.startswith("hinf"):
        return hinf_spec(committed_hinf()["provenance"]["design"], law.endswith("-afb"),
                         ff_load, ts_s)
    gains = PpiGains()
    cp = DiscreteSS.from_continuous(position_controller(gains), ts_s)
    cv = DiscreteSS.from_continuous(velocity_controller(gains), ts_s)
    provenance = {
        "gains": {"kpp_per_s": gains.kpp_per_s, "kvp_nms_per_rad": gains.kvp_nms_per_rad,
                  "tvi_s": gains.tvi_s},
        "source": "Table 4",
    }
    return _spec(law, cp, cv, provenance, ff_load, ts_s)


def hinf_spec(design: dict[str, Any], afb: bool = False, ff_load: Load = Load.KG15,
              ts_s: float = TS_S) -> ControllerSpec:
    """The 2-DoF H-inf controller of a design (``HinfResult.provenance()``).

    Parameters
    ----------
    design : the design's provenance; its ``k1_k2`` are the continuous K1, K2
    afb : with acceleration feedback (and the feedforward of eq 40)
    ff_load, ts_s : as for :func:`build`
    """
    from bench.design.hinf import HinfController

    controller = HinfController.from_dict(design["k1_k2"])
    cp, cv = controller.discrete(ts_s)
    provenance: dict[str, Any] = {
        "source": "fixed-structure H-inf design, Cp = K1/K2, Cv = K2 (eqs 35-36)",
        "design": design,
    }
    return _spec("hinf-afb" if afb else "hinf", cp, cv, provenance, ff_load, ts_s)


def _spec(law: str, cp: DiscreteSS, cv: DiscreteSS, provenance: dict[str, Any],
          ff_load: Load, ts_s: float) -> ControllerSpec:
    """Add the feedforward and, for the ``-afb`` laws, the acceleration feedback."""
    provenance = provenance | {"discretization": "tustin", "ts_s": ts_s}
    if law == "ppi":
        return ControllerSpec(law, cp, cv, provenance=provenance)
    afb = law.endswith("-afb")
    model = TwoMassModel.from_arm(arm_params(ff_load))
    fa = afb_gain(model) if afb else 0.0
    ff = DiscreteSS.from_continuous(feedforward_system(model, DEFAULT_WC_RAD_S, fa), ts_s)
    provenance |= {"feedforward": {"model": "two-mass, eqs 7-10", "load_kg": ff_load.kg,
                                   "wc_rad_s": DEFAULT_WC_RAD_S,
                                   "afb_compensation": "eq 40" if afb else None}}
    if afb:
        provenance |= {"afb": {"gain_kgm2": fa, "rd": DEFAULT_RD, "load_kg": ff_load.kg,
                               "source": "eqs 41-42, Table 7",
                               "estimate": "filtered second difference of the arm encoder "
                                           "(bench.controller.master.ArmAccelerationEstimator)"}}
    return ControllerSpec(law, cp, cv, ff, afb_gain=fa, provenance=provenance)


def committed_hinf() -> dict[str, Any]:
    """The committed H-inf controller file as a dict (ControllerSpec JSON).

    Raises
    ------
    ConfigError
        If the file is missing or unreadable.
    """
    try:
        text = resources.files("bench").joinpath("data", HINF_FILE).read_text()
        data: dict[str, Any] = json.loads(text)
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"committed H-inf design bench/data/{HINF_FILE} unreadable: {err}"
                          ) from err
    return data
