"""Expected reactions to faults, judged from what the run's processes recorded.

Each fault kind has its reactions (docs/faults.md has the table); each is a
criterion ``{"name", "passed", "limit", "measured", "reason"}`` in
``metrics.json["fault_reactions"]``. A reaction that did not happen fails
the run (exit code 1) and the verdict names it.

Reaction keys of a spec:

``hold_deg``
    How far (deg) the true arm may stray from the reference while the fault
    lasts and for ``within`` cycles after (default 0.5; encoder jumps add
    the jump).
``within``
    Cycles the master may take to report a loss, a reboot or an EMCY
    (default 1: in the cycle it happens or the next).

The master's numbers (lost cycles, stop reason, reboot seen) come from its
own record; the truth (arm angle, applied torque, drive state) from the
drive's; the frames a fault hit from the embedded bus.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench.faults.spec import FaultSpec, Window
from protocols import cob
from protocols.cia402 import State

#: What the drive applies at most without derating (Nm, 0x6072 default).
PEAK_NM = 3.8
DEFAULT_HOLD_DEG = 0.5
#: Real time: the wall time of cycles without TPDO1 after which the built-in master
#: stops (its ``loss_timeout_s``).
REALTIME_LOSS_S = 1.0
#: Reactions that are a stop of the run by the master.
STOP_REACTIONS = frozenset({"master_stops_safely", "master_detects_reboot",
                            "master_reports_bus_off", "drive_faults_on_lost_heartbeat",
                            "master_reports_disabled"})


@dataclass
class RunFacts:
    """What the reactions are judged on.

    Attributes
    ----------
    ts_s : cycle time (s)
    seed : the run's seed
    node_id : drive node id
    drive : the drive's record arrays (``time_s``, ``theta_a``, ``tau_applied_nm``,
        ``state``), one entry per SYNC it handled
    ctrl : the master's record arrays (``ref_deg``, ``emergencies``, ...)
    meta : the master's meta (lost cycles, stop, reboot)
    drive_stats : the drive's counters
    bus_faults : frames hit per fault action on the embedded bus
    controller_exit : the controller process's exit code
    max_lost_cycles : the master's limit of lost cycles in a row
    tpdo2_every : TPDO2's period in SYNCs (its transmission type)
    """

    ts_s: float
    seed: int
    node_id: int
    drive: Mapping[str, np.ndarray]
    ctrl: Mapping[str, np.ndarray]
    meta: dict[str, Any]
    drive_stats: dict[str, Any]
    bus_faults: dict[str, int]
    controller_exit: int
    max_lost_cycles: int = 20
    tpdo2_every: int = 1

    @property
    def enable(self) -> int:
        return int(self.ctrl["enable_cycle"])

    @property
    def stop(self) -> dict[str, Any]:
        return self.meta.get("stop") or {}


def _crit(name: str, passed: bool, limit: Any, measured: Any, reason: str) -> dict[str, Any]:
    return {"name": name, "passed": bool(passed), "limit": limit, "measured": measured,
            "reason": reason}


def _window_end(w: Window, cycles: int) -> int:
    end = w.end()
    if w.every is not None or end is None:
        return cycles
    return min(end, cycles)


def _arm_error(f: RunFacts, first: int, last: int) -> float:
    """Largest |true arm - shaped reference| (deg) over SYNCs first..last (inclusive).

    The shaped reference (``ref_ff_deg``, the law's feed-forward ``r_arm``) is
    the path the law steers the arm along; the step reference (``ref_deg``) is
    ahead of it by the whole move's lag (over 0.6 deg in the middle of the
    default move), which is no fault's doing.
    """
    drive = f.drive
    ref = f.ctrl["ref_ff_deg"] if "ref_ff_deg" in f.ctrl else f.ctrl["ref_deg"]
    worst = 0.0
    for sync in range(max(first, f.enable), last + 1):
        j, k = sync - 1, sync - f.enable
        if not (0 <= j < len(drive["theta_a"]) and 0 <= k < len(ref)):
            continue
        worst = max(worst, abs(math.degrees(float(drive["theta_a"][j])) - float(ref[k])))
    return worst


def _max_torque(f: RunFacts, first: int, last: int) -> float:
    tau = f.drive["tau_applied_nm"]
    seg = tau[max(0, first - 1): max(0, last)]
    return float(np.max(np.abs(seg))) if len(seg) else 0.0


def _torque(f: RunFacts, spec: FaultSpec, w: Window, cycles: int) -> dict[str, Any]:
    if spec.kind == "derate":
        end = _window_end(w, cycles)
        # The torque in the dead time when the limit dropped was commanded before it.
        delay = 1 + math.ceil(1e-9 + float(f.meta.get("dead_time_s", f.ts_s)) / f.ts_s)
        limit = float(spec.params["nm"])
        measured = _max_torque(f, w.start + delay, end)
        return _crit("torque_within_limit", measured <= limit + 1e-9, limit, measured,
                     f"applied torque during the derating (Nm, from SYNC {w.start + delay})")
    measured = _max_torque(f, 1, cycles)
    return _crit("torque_within_limit", measured <= PEAK_NM + 1e-9, PEAK_NM, measured,
                 "largest applied torque of the run (Nm)")


#: Faults that move the arm off its path (lost or bent commands, bent counts, a
#: changed plant): another fault's ``arm_holds`` is not judged once one of them began.
ARM_FAULTS = frozenset({"drop", "delay", "corrupt", "busoff", "power-cycle", "master-die",
                        "encoder-jump", "encoder-stuck", "encoder-noise", "derate",
                        "dead-time"})


def _next_arm_fault(specs: tuple[FaultSpec, ...], spec: FaultSpec, w: Window,
                    f: RunFacts) -> tuple[int, str] | None:
    """The first SYNC, after ``spec``'s start, at which another fault that moves the
    arm begins (and that fault), or None."""
    later = [(o.window(f.ts_s, f.seed).start, o.text) for o in specs
             if o is not spec and o.kind in ARM_FAULTS]
    later = [x for x in later if x[0] > w.start]
    return min(later) if later else None


def _holds(f: RunFacts, spec: FaultSpec, w: Window, cycles: int,
           extra_deg: float = 0.0, until: tuple[int, str] | None = None) -> dict[str, Any]:
    """``until``: another fault that moves the arm began at this SYNC: the arm is
    judged up to the SYNC before it (what follows is that fault's to answer for)."""
    within = int(spec.reaction.get("within", 1))
    limit = spec.reaction.get("hold_deg", DEFAULT_HOLD_DEG) + extra_deg
    end = _window_end(w, cycles)
    last = min(end + within, cycles)
    reason = (f"largest |true arm - shaped reference| (deg) from SYNC {w.start} to the "
              f"fault's end + {within}")
    if until is not None and until[0] - 1 < last:
        last = until[0] - 1
        reason += f", cut at SYNC {last}: {until[1]} began at SYNC {until[0]}"
    measured = _arm_error(f, w.start, last)
    return _crit("arm_holds", measured <= limit, limit, measured, reason)


def _completes(f: RunFacts, spec: FaultSpec, end: dict[str, Any]) -> dict[str, Any]:
    limit = spec.reaction.get("hold_deg", DEFAULT_HOLD_DEG)
    error = abs(float(end.get("final_error_deg", math.inf)))
    ok = f.controller_exit == 0 and not end.get("diverged") and error <= limit
    got = (f"ran to the end, final error {error:.4g} deg" if f.controller_exit == 0
           else f"controller exit {f.controller_exit}: {f.stop.get('message', '')}")
    return _crit("move_completes", ok, f"exit 0, not diverged, final |error| <= {limit:g} deg",
                 got, "after the fault the run goes on to its end and the arm reaches the "
                 "target")


def lost_syncs(f: RunFacts) -> list[int]:
    """The SYNCs whose TPDOs the master lost after enable (lockstep), ascending.

    The master's ``late`` entry ``k`` is the SYNC it sent after the cycle
    paired with SYNC ``enable + k``, i.e. SYNC ``enable + k + 1``.
    """
    late = np.asarray(f.ctrl.get("late", ()), dtype=np.int64).reshape(-1)
    return [f.enable + 1 + int(k) for k in np.flatnonzero(late)]


def _lost_in(f: RunFacts, first: int, last: int) -> list[int]:
    """Lost SYNCs in first..last (inclusive)."""
    return [c for c in lost_syncs(f) if first <= c <= last]


def _others_lose(specs: tuple[FaultSpec, ...], spec: FaultSpec) -> bool:
    """Whether another fault of the schedule can cost cycles (bus faults but corrupt,
    delay and babble, a reboot)."""
    costly = {"drop", "error", "burst", "busoff", "power-cycle", "stall", "master-die"}
    return any(o is not spec and o.kind in costly for o in specs)


def _no_loss(f: RunFacts, spec: FaultSpec, w: Window, cycles: int) -> dict[str, Any]:
    within = int(spec.reaction.get("within", 1))
    last = min(_window_end(w, cycles) + within, cycles)
    lost = _lost_in(f, w.start, last)
    return _crit("no_lost_cycles", not lost, 0, len(lost),
                 f"cycles the master lost from SYNC {w.start} to the fault's end + {within}: "
                 "retransmitted or ignored frames cost it none")


def _lost(f: RunFacts, spec: FaultSpec, w: Window, hits: int, every: int = 1,
          others: bool = False) -> list[dict[str, Any]]:
    """``every``: the hit frame's period in SYNCs. A TPDO sent every n SYNCs is first
    hit at its first SYNC in the window, up to n - 1 after the window's start, and
    its loss alone never makes ``max_lost_cycles`` in a row when n > 1 (the cycles
    between bring TPDO1)."""
    within = int(spec.reaction.get("within", 1)) + every - 1
    cycles = max(len(f.drive["time_s"]), f.enable + len(f.ctrl.get("late", ())))
    last = min(_window_end(w, cycles) + within, cycles + 1)
    window_lost = _lost_in(f, w.start, last)
    lost = len(window_lost)
    first: int | None = window_lost[0] if window_lost else None
    if w.start <= f.enable and first is None and f.meta.get("first_lost_cycle") is not None:
        # Lost during the enable sequence, which has no per-cycle entries.
        first, lost = int(f.meta["first_lost_cycle"]), int(f.meta.get("lost_cycles", 0))
    out = []
    if hits == 0:
        out.append(_crit("master_reports_lost", lost == 0, 0, lost,
                         f"no frame was hit, so no cycle from SYNC {w.start} to the fault's "
                         f"end + {within} may be lost"))
        return out
    delay = None if first is None else first - w.start
    late = w.p >= 1.0 and delay is not None and delay > within
    out.append(_crit("master_reports_lost", first is not None and not late,
                     f"first lost at SYNC {w.start}..{w.start + within}" if w.p >= 1.0
                     else f"first lost at or after SYNC {w.start}",
                     {"lost_cycles": lost, "first_lost_cycle": first, "frames_hit": hits},
                     f"the master counts the cycles whose TPDOs did not come (SYNC "
                     f"{w.start} to the fault's end + {within})"))
    if not others and not f.stop and w.every is None and last <= cycles:
        after = [c for c in lost_syncs(f) if c > last]
        out.append(_crit("master_recovers", not after, 0,
                         {"lost_after": len(after), "first": after[0] if after else None},
                         f"cycles lost after the fault's end + {within} (SYNC {last}): the "
                         "master is back in step with the drive"))
    limit = f.max_lost_cycles
    if f.meta.get("clock") == "realtime":
        # Real time: the streak must also span the master's loss_timeout_s of wall time.
        limit = max(limit, math.ceil(REALTIME_LOSS_S / f.ts_s - 1e-9))
    stop_cycle = f.stop.get("cycle")
    by_loss = f.stop.get("reason") == "TpdoLossError"
    ours = by_loss and stop_cycle is not None and w.start <= int(stop_cycle) <= last
    # A stop for another reason before the limit could be reached leaves nothing to judge.
    earlier = stop_cycle is not None and not by_loss and int(stop_cycle) < w.start + limit
    if ours or (w.p >= 1.0 and (w.length is None or w.length >= limit) and not earlier
                and every == 1
                and spec.kind in ("drop", "busoff") and w.start + limit <= cycles + 1):
        ok = ours and f.controller_exit == 1
        out.append(_crit("master_stops_safely", ok, f"stop after {limit} lost cycles in a row",
                         f.stop.get("message", "did not stop"),
                         "past its limit of lost cycles the master stops the run safely"))
    return out


def _heartbeat_lost(f: RunFacts, spec: FaultSpec, consumer_ms: float) -> dict[str, Any]:
    """A real-time stall past the drive's heartbeat consumer time: EMCY 0x8130, FAULT
    (0x6007 = 1, the EDS default) and the master stops naming it."""
    code = 0x8130
    raised = int(f.drive_stats.get(f"emcy_{code:04X}", 0))
    em = np.asarray(f.ctrl["emergencies"]).reshape(-1, 3)
    seen = int(np.count_nonzero(em[:, 1] == code)) if len(em) else 0
    message = str(f.stop.get("message", ""))
    ok = (raised >= 1 and seen >= 1 and f.stop.get("reason") == "DriveFaultError"
          and "0x8130" in message and f.controller_exit == 1)
    return _crit("drive_faults_on_lost_heartbeat", ok,
                 f"EMCY 0x8130 raised and seen, the master stops naming it (stall "
                 f"{spec.params['ms']:g} ms > consumer {consumer_ms:g} ms)",
                 {"raised": raised, "seen": seen, "stop": message or None},
                 "the drive's heartbeat consumer sees the master stall: EMCY 0x8130, "
                 "FAULT per 0x6007, and the master stops with the EMCY named")


def _disabled(f: RunFacts, spec: FaultSpec, w: Window) -> list[dict[str, Any]]:
    """A corrupted RPDO whose controlword took the drive out of OPERATION ENABLED:
    the master must see it in the statusword (TPDO2) and stop."""
    # The drive's entries up to the master's last SYNC of the move: the SYNC after it
    # carries the master's SHUTDOWN (or its safe stop), and is the drive's last entry
    # whether or not it missed SYNCs before (then its entries are that many fewer).
    last = f.enable + len(f.ctrl.get("late", ()))
    states = np.asarray(f.drive["state"])
    missed = max(0, last + 1 - len(states))
    states = states[:min(last, len(states) - 1)]
    # The drive applies the flipped controlword at the SYNC after the frame: look
    # there (its entry is up to ``missed`` earlier), not at what later faults did.
    first = max(0, w.start - 1 - missed)
    end = _window_end(w, last) + 2
    after = np.flatnonzero(states[first:end] != int(State.OPERATION_ENABLED))
    if not len(after):
        return []
    left = first + 1 + int(after[0])
    within = int(spec.reaction.get("within", 1)) + f.tpdo2_every
    stop_cycle = f.stop.get("cycle")
    ok = (f.stop.get("reason") == "DriveDisabledError" and stop_cycle is not None
          and int(stop_cycle) <= left + within + 1 and f.controller_exit == 1)
    return [_crit("master_reports_disabled", ok,
                  f"stop by SYNC {left + within + 1} (the drive left OPERATION ENABLED at "
                  f"SYNC {left})", f.stop.get("message", "did not stop"),
                  "a controlword the bus corrupted disabled the drive: the master sees "
                  "it in the statusword and stops the run safely")]


def _rebooted(f: RunFacts, spec: FaultSpec, w: Window, cycles: int,
              end: dict[str, Any]) -> list[dict[str, Any]]:
    """A power cycle: the master sees the boot-up and, by its policy (``on_reboot``
    in its meta), stops or re-initialises the drive and goes on."""
    within = int(spec.reaction.get("within", 1))
    seen = f.meta.get("rebooted_cycle")
    reinit = f.meta.get("on_reboot", "stop") == "reinit"
    boot = next((r for r in f.meta.get("reboots") or []
                 if w.start <= int(r["boot_up"]) <= w.start + within), None)
    if boot is not None:
        seen = int(boot["boot_up"])
    in_time = seen is not None and w.start <= seen <= w.start + within
    out = []
    if not reinit:
        ok = in_time and f.stop.get("reason") == "DriveRebootedError"
        out.append(_crit("master_detects_reboot", ok,
                         f"boot-up seen at SYNC {w.start}..{w.start + within}, stop",
                         {"rebooted_cycle": seen, "stop": f.stop.get("message")},
                         "the master sees the boot-up and stops (policy: stop)"))
        last = cycles
    else:
        out.append(_crit("master_detects_reboot", in_time,
                         f"boot-up seen at SYNC {w.start}..{w.start + within}",
                         {"rebooted_cycle": seen}, "the master sees the boot-up "
                         "(policy: reinit)"))
        # Start, then SWITCH ON DISABLED -> READY TO SWITCH ON -> SWITCHED ON ->
        # OPERATION ENABLED: a statusword (TPDO2) each, its phase up to a period.
        limit = w.start + within + 5 * f.tpdo2_every
        enabled = None if boot is None else boot.get("enabled")
        states = np.asarray(f.drive["state"])
        drive_on = (enabled is not None and enabled - 1 < len(states)
                    and int(states[enabled - 1]) == int(State.OPERATION_ENABLED))
        ok = enabled is not None and int(enabled) <= limit and drive_on
        out.append(_crit("master_recovers", ok, f"OPERATION ENABLED again by SYNC {limit}",
                         {"enabled_cycle": enabled, "drive_enabled": drive_on,
                          "stop": f.stop.get("message")},
                         "after the reboot the master configures the drive again, starts "
                         "it and enables it (CiA 402) with zero torque"))
        last = int(enabled) - 1 if enabled is not None else cycles
    # Re-initialised, the drive may be enabled once the master had a statusword after
    # its NMT START to answer (a TPDO2 period): not before.
    quiet = min(last, w.start + within + f.tpdo2_every) if reinit else last
    states = f.drive["state"][max(0, w.start - 1):max(0, quiet)]
    enabled_n = int(np.count_nonzero(states == int(State.OPERATION_ENABLED)))
    out.append(_crit("drive_disabled_after_reboot", enabled_n == 0, 0, enabled_n,
                     f"SYNCs in OPERATION ENABLED from SYNC {w.start} to {quiet} (defaults: "
                     "the drive waits for a new enable)"))
    after = _max_torque(f, w.start + 3, last)
    out.append(_crit("no_torque_after_reboot", after == 0.0, 0.0, after,
                     "applied torque once the dead time has passed (Nm)"
                     + (", up to the new enable" if reinit else "")))
    if reinit:
        out.append(_completes(f, spec, end))
    return out


def _not_reached(f: RunFacts, w: Window, cycles: int) -> str | None:
    """Why a fault never acted (the run had stopped before its window), or None."""
    stop_cycle = f.stop.get("cycle")
    if stop_cycle is not None and w.start > int(stop_cycle):
        return (f"the master stopped the run at SYNC {stop_cycle} ({f.stop.get('reason')}), "
                f"before the fault's first SYNC {w.start}")
    last = cycles + 1  # the master's last SYNC (its SHUTDOWN)
    if w.start > last:
        return f"the run's last SYNC was {last}, the fault starts at SYNC {w.start}"
    return None


def judge(specs: tuple[FaultSpec, ...], f: RunFacts,
          end: dict[str, Any]) -> list[dict[str, Any]]:
    """The reactions of every fault in ``specs`` (list of criteria); ``end`` holds the
    run's move metrics (``final_error_deg``, ``diverged``)."""
    # The master's SYNCs (the drive handled fewer when it missed some).
    cycles = max(len(f.drive["time_s"]), f.enable + len(f.ctrl.get("late", ())))
    tpdos = {cob.tpdo_id(1, f.node_id), cob.tpdo_id(2, f.node_id), cob.SYNC_ID}
    out: list[dict[str, Any]] = []
    for spec in specs:
        w = spec.window(f.ts_s, f.seed)
        kind, params = spec.kind, spec.params
        here: list[dict[str, Any]] = []
        until = _next_arm_fault(specs, spec, w, f)
        why_not = None if kind in ("master-die", "boot-delay") else _not_reached(f, w, cycles)
        if why_not is not None:
            out.append({**_crit("not_reached", True, "-", why_not,
                                "the fault's window lies after the run's end: no reaction "
                                "to judge"), "fault": spec.text})
            continue
        if kind in ("drop", "delay", "corrupt", "error"):
            hits = int(f.bus_faults.get(kind, 0))
            if kind == "error":
                here += [_no_loss(f, spec, w, cycles), _completes(f, spec, end)]
            elif kind in ("corrupt", "delay"):
                # A delayed TPDO comes late within its cycle (the next frame on the bus
                # frees it) or is lost; either way the law must not be thrown.
                here += [_holds(f, spec, w, cycles, until=until), _torque(f, spec, w, cycles)]
                if kind == "corrupt" and params["cob"] == cob.rpdo_id(1, f.node_id):
                    here += _disabled(f, spec, w)
            elif params["cob"] in tpdos:
                every = f.tpdo2_every if params["cob"] == cob.tpdo_id(2, f.node_id) else 1
                here += _lost(f, spec, w, hits, every, _others_lose(specs, spec))
                here.append(_holds(f, spec, w, cycles, until=until))
            elif params["cob"] == cob.rpdo_id(1, f.node_id):
                missed = int(f.drive_stats.get("rpdo_missed", 0))
                ok = (missed >= 1) == (hits >= 1) and missed <= hits
                here.append(_crit("drive_reports_missing_rpdo", ok, {"frames_hit": hits},
                                  missed, "the drive counts each SYNC without a new RPDO"))
                here.append(_holds(f, spec, w, cycles, until=until))
            else:
                here += [_no_loss(f, spec, w, cycles)]
        elif kind == "burst":
            here += [_no_loss(f, spec, w, cycles), _completes(f, spec, end)]
        elif kind == "busoff":
            if params.get("node", "drive") == "master":
                ok = f.controller_exit == 4 and "bus" in f.stop.get("message", "").lower()
                here.append(_crit("master_reports_bus_off", ok, "exit 4, bus failure reported",
                                  f"exit {f.controller_exit}: {f.stop.get('message', '')}",
                                  "a master that is bus-off says so and exits non-zero"))
            else:
                hits = int(f.bus_faults.get("bus_off_events", 0))
                here += _lost(f, spec, w, hits, 1, _others_lose(specs, spec))
        elif kind == "babble":
            here += [_no_loss(f, spec, w, cycles), _completes(f, spec, end)]
        elif kind == "stall":
            missed = int(f.drive_stats.get("rpdo_missed", 0))
            if f.meta.get("clock", "lockstep") == "lockstep":
                within = int(spec.reaction.get("within", 1))
                lost = len(_lost_in(f, w.start, w.start + within))
                # The drive counts missing RPDOs per run, not per cycle: other faults
                # that cost frames leave only the master's count of the stall's cycles.
                others = _others_lose(specs, spec)
                here.append(_crit("lockstep_unaffected", lost == 0 and (others or missed == 0),
                                  0, {"lost_cycles": lost,
                                      "rpdo_missed": None if others else missed},
                                  "in lockstep simulated time waits with the master: it loses "
                                  f"no cycle at SYNC {w.start}..{w.start + within}"
                                  + ("" if others else " and the drive misses no RPDO")))
            else:
                here.append(_crit("drive_reports_missing_rpdo", missed >= 1, ">= 1", missed,
                                  "in real time the drive counts the cycles without RPDO"))
            consumer_ms = float(f.meta.get("heartbeat_consumer_ms") or 0)
            if f.meta.get("clock") == "realtime" and consumer_ms and (
                    spec.params["ms"] > consumer_ms):
                here.append(_heartbeat_lost(f, spec, consumer_ms))
            else:
                here.append(_completes(f, spec, end))
        elif kind == "power-cycle":
            here += _rebooted(f, spec, w, cycles, end)
        elif kind == "boot-delay":
            here.append(_completes(f, spec, end))
        elif kind == "master-die":
            continue  # judged by the runner: there is no master record
        elif kind == "emcy-storm":
            code = int(params.get("code", 0xFF00))
            sent = int(f.drive_stats.get(f"emcy_{code:04X}", 0))
            em = np.asarray(f.ctrl["emergencies"]).reshape(-1, 3)
            seen = int(np.count_nonzero(em[:, 1] == code)) if len(em) else 0
            here.append(_crit("master_reports_emcy", 1 <= seen <= sent,
                              f"1..{sent} (EMCY the drive raised)", seen,
                              f"EMCY 0x{code:04X} frames the master received and logged"))
            here.append(_completes(f, spec, end))
        else:  # encoder-*, derate, dead-time
            extra = 0.0
            if kind == "encoder-jump" and params.get("enc", "arm") == "arm":
                extra = abs(params["counts"]) * 360.0 / 2**20
            here.append(_holds(f, spec, w, cycles, extra, until))
            here.append(_torque(f, spec, w, cycles))
        for c in here:
            c["fault"] = spec.text
        out += here
    return _stops_of_others(out, bool(f.stop))


def _stops_of_others(out: list[dict[str, Any]], stopped: bool) -> list[dict[str, Any]]:
    """A move that did not complete because another fault's expected stop ended the run
    (the master stopped as that fault's reaction demands) is not this fault's failure."""
    if not stopped:
        return out
    stoppers = [r for r in out if r["passed"] and r["name"] in STOP_REACTIONS]
    for i, r in enumerate(out):
        if r["name"] != "move_completes" or r["passed"]:
            continue
        other = next((x for x in stoppers if x["fault"] != r["fault"]), None)
        if other is not None:
            out[i] = {**_crit("stopped_by_other_fault", True, "-", r["measured"],
                              f"the run was stopped by the expected reaction {other['name']} "
                              f"to {other['fault']}; whether the move completes after this "
                              "fault cannot be judged"), "fault": r["fault"]}
    return out
