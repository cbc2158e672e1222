"""Deliberate single bugs in the drive, and the drive process that carries one.

Each :class:`Mutant` is one small source patch of one function of the drive
(or of the ``protocols`` code the drive runs on), named after what it breaks,
with the conformance checks that must fail because of it. The patch is
applied inside the drive process only: ``python -m tests.mutants NAME
<drive arguments>`` patches, then runs ``drive_emulator``'s ``main`` with
the arguments the conformance suite's own emulator gets
(:func:`bench.conformance.emulator.emulator_args`). The suite process and
the test process never see a mutated function.

A patch names its target (``module:Qualified.name``), a fragment of the
target's current source and its replacement. The fragment must occur exactly
once in the target, else the mutant does not apply and the launcher exits
with :data:`EXIT_STALE` before the drive starts: a drive change that moves
the code fails the mutation test loudly instead of leaving a mutant that
tests nothing.

PDO mutants (``pdo.*``) point at code another change may move (the default
mapping, ``drive_emulator/pdo_engine.py``); they are few and re-pointed by
name after such a merge.
"""

from __future__ import annotations
import __future__

import argparse
import importlib
import inspect
import os
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

#: Exit code of the launcher when a patch no longer fits its target.
EXIT_STALE = 70
#: Exit code of the launcher for an unknown mutant name.
EXIT_USAGE = 2

#: The name of the unmutated drive, run through the same launcher.
NO_MUTANT = "none"

ROOT = Path(__file__).resolve().parents[1]


class MutantError(Exception):
    """A mutant's patch does not apply to the current code."""


@dataclass(frozen=True)
class Mutant:
    """One deliberate bug.

    Attributes
    ----------
    name : str
        ``area.what``, e.g. ``sdo.abort_code.write_read_only``.
    target : str
        ``module:Qualname`` of the function (or property) to patch.
    old, new : str
        A fragment of the target's dedented source, and what replaces it.
    breaks : str
        What the bug breaks, in CiA 301 / 402 terms (for the report).
    caught_by : tuple of str
        Checks that must fail against a drive with this bug.
    whole_suite : bool
        The bug is in what the suite relies on between categories (the
        resets, the power-on values): run every category, not only those of
        :attr:`caught_by` (see :func:`categories_to_run`).
    needs : tuple of str
        Categories that must run too, because the bug only shows after what
        their checks leave behind.
    """

    name: str
    target: str
    old: str
    new: str
    breaks: str
    caught_by: tuple[str, ...]
    whole_suite: bool = False
    needs: tuple[str, ...] = ()

    def _resolve(self) -> tuple[ModuleType, Any, str, Any, Any]:
        module_name, _, qualname = self.target.partition(":")
        try:
            module = importlib.import_module(module_name)
            owner: Any = module
            parts = qualname.split(".")
            for part in parts[:-1]:
                owner = getattr(owner, part)
            raw = inspect.getattr_static(owner, parts[-1])
        except (ImportError, AttributeError) as err:
            raise MutantError(f"mutant {self.name}: no target {self.target}: {err}") from err
        func = raw.fget if isinstance(raw, property) else getattr(raw, "__func__", raw)
        if not inspect.isfunction(func):
            raise MutantError(f"mutant {self.name}: {self.target} is no function")
        return module, owner, parts[-1], raw, func

    def patched_source(self) -> str:
        """The target's source with the patch applied.

        Raises
        ------
        MutantError
            The fragment does not occur exactly once in the target.
        """
        *_, func = self._resolve()
        source = textwrap.dedent(inspect.getsource(func))
        found = source.count(self.old)
        if found != 1:
            raise MutantError(
                f"mutant {self.name}: the patch does not apply, {self.target} contains its "
                f"fragment {found} times (expected once): {self.old!r}")
        return source.replace(self.old, self.new)

    def apply(self) -> None:
        """Install the patched function in its class or module (this process only)."""
        module, owner, attr, raw, _ = self._resolve()
        source = self.patched_source()
        flags = __future__.annotations.compiler_flag
        try:
            code = compile(source, f"<mutant {self.name}: {self.target}>", "exec",
                           flags=flags, dont_inherit=True)
        except SyntaxError as err:
            raise MutantError(f"mutant {self.name}: patched source does not compile: "
                              f"{err}") from err
        namespace: dict[str, Any] = {}
        exec(code, module.__dict__, namespace)
        patched = namespace[attr]
        if isinstance(raw, property) != isinstance(patched, property):
            raise MutantError(f"mutant {self.name}: the patch changed what {self.target} is")
        setattr(owner, attr, patched)


def _m(name: str, target: str, old: str, new: str, breaks: str, *caught_by: str,
       whole_suite: bool = False, needs: tuple[str, ...] = ()) -> Mutant:
    return Mutant(name, target, old, new, breaks, caught_by, whole_suite, needs)


_OD = "protocols.od:ObjectDictionary"
_SDO = "protocols.sdo:SdoServer"
_NODE = "drive_emulator.node:DriveNode"
_SM = "protocols.cia402:StateMachine"
_DRIVE = "drive_emulator.cia402_drive:Cia402Drive"

MUTANTS: tuple[Mutant, ...] = (
    # -- SDO: abort codes and the transfer protocols --------------------------
    _m("sdo.abort_code.write_read_only", f"{_OD}.check_write",
       "sdo_abort(AbortCode.WRITE_OF_READ_ONLY)", "sdo_abort(AbortCode.UNSUPPORTED_ACCESS)",
       "download of a read-only object answers 0x06010000, not 0x06010002",
       "sdo.abort.write_read_only", "od.read_only"),
    _m("sdo.abort_code.read_write_only", f"{_OD}.read",
       "sdo_abort(AbortCode.READ_OF_WRITE_ONLY)", "sdo_abort(AbortCode.UNSUPPORTED_ACCESS)",
       "upload of a write-only object answers 0x06010000, not 0x06010001",
       "sdo.abort.read_write_only", "od.write_only"),
    _m("sdo.abort_code.object_does_not_exist", f"{_OD}.entry",
       "sdo_abort(AbortCode.OBJECT_DOES_NOT_EXIST)",
       "sdo_abort(AbortCode.SUB_INDEX_DOES_NOT_EXIST)",
       "an absent object answers 0x06090011 (sub-index), not 0x06020000",
       "sdo.abort.object_does_not_exist", "od.absent"),
    _m("sdo.abort_code.sub_index_does_not_exist", f"{_OD}.entry",
       "sdo_abort(AbortCode.SUB_INDEX_DOES_NOT_EXIST)",
       "sdo_abort(AbortCode.OBJECT_DOES_NOT_EXIST)",
       "an absent sub-index answers 0x06020000 (object), not 0x06090011",
       "sdo.abort.sub_index_does_not_exist", "od.absent"),
    _m("sdo.abort_code.length_too_high", "protocols.od:_check_length",
       "sdo_abort(AbortCode.LENGTH_TOO_HIGH)", "sdo_abort(AbortCode.GENERAL_ERROR)",
       "too many bytes for the type answer 0x08000000, not 0x06070012 (or 0x06070010)",
       "sdo.abort.length_too_high"),
    _m("sdo.abort_code.length_too_low", "protocols.od:_check_length",
       "sdo_abort(AbortCode.LENGTH_TOO_LOW)", "sdo_abort(AbortCode.GENERAL_ERROR)",
       "too few bytes for the type answer 0x08000000, not 0x06070013 (or 0x06070010)",
       "sdo.abort.length_too_low"),
    _m("sdo.abort_code.length_mismatch", f"{_SDO}._finish_download",
       "sdo_abort(AbortCode.LENGTH_MISMATCH)", "sdo_abort(AbortCode.GENERAL_ERROR)",
       "fewer bytes than the segmented download indicated answer 0x08000000, not 0x06070010 "
       "(or 0x06070013)",
       "sdo.abort.length_mismatch"),
    _m("sdo.abort_code.value_too_high", "protocols.od:_check_limits",
       "sdo_abort(AbortCode.VALUE_TOO_HIGH)", "sdo_abort(AbortCode.INVALID_VALUE)",
       "a value above HighLimit answers 0x06090030, not 0x06090031",
       "sdo.abort.value_too_high"),
    _m("sdo.abort_code.value_too_low", "protocols.od:_check_limits",
       "sdo_abort(AbortCode.VALUE_TOO_LOW)", "sdo_abort(AbortCode.VALUE_TOO_HIGH)",
       "a value below LowLimit answers 0x06090031, not 0x06090032",
       "sdo.abort.value_too_low"),
    _m("sdo.abort_code.invalid_command", f"{_SDO}.handle",
       "if transfer is None:\n        return self._abort(AbortCode.COMMAND_SPECIFIER_INVALID)",
       "if transfer is None:\n        return self._abort(AbortCode.GENERAL_ERROR)",
       "a segment request with no transfer in progress answers 0x08000000, not 0x05040001",
       "sdo.abort.invalid_command"),
    _m("sdo.abort_code.reserved_transmission_type", f"{_OD}._check_pdo_comm",
       "(241 <= value <= 251 or", "(246 <= value <= 251 or",
       "reserved TPDO transmission types 241-245 accepted (0x06090030 expected)",
       "sdo.abort.invalid_value"),
    _m("sdo.abort_code.not_mappable", f"{_OD}._mapped_bits",
       "or not mapped.pdo_mappable\n", "",
       "an object that is not PDO-mappable can be mapped (0x06040041 expected)",
       "sdo.abort.not_mappable"),
    _m("sdo.abort_code.mapping_too_long", f"{_OD}._check_pdo_map",
       "if total > PDO_MAX_BITS:", "if total > 2 * PDO_MAX_BITS:",
       "a mapping of more than 64 bits is accepted (0x06040042 expected)",
       "sdo.abort.mapping_too_long"),
    _m("sdo.toggle.not_checked", f"{_SDO}._upload_segment",
       "if request.toggle != transfer.toggle:", "if False:",
       "the toggle bit of upload segment requests is not checked (0x05030000 expected)",
       "sdo.abort.toggle_bit"),
    _m("sdo.toggle.upload_not_alternated", f"{_SDO}._upload_segment",
       "transfer.toggle ^= 1", "pass",
       "the server does not alternate the toggle bit of upload segments",
       "sdo.segmented_upload", "od.readable"),
    _m("sdo.toggle.download_response_stuck", f"{_SDO}._download_segment",
       "(_SCS_DOWNLOAD_SEGMENT << 5) | (transfer.toggle << 4)", "(_SCS_DOWNLOAD_SEGMENT << 5)",
       "download segment responses always carry toggle 0",
       "sdo.segmented_download"),
    _m("sdo.timeout.never", f"{_SDO}._expired",
       "return now_s - transfer.last_s > self.timeout_s", "return False",
       "a transfer whose client went silent is never aborted (0x05040000)",
       "sdo.abort.timeout"),
    _m("sdo.block.upload_crc", f"{_SDO}._block_upload_ack",
       "crc16_ccitt(transfer.data) if", "crc16_ccitt(transfer.data[:-1]) if",
       "block upload ends with a CRC that leaves out the last byte",
       "sdo.block_upload"),
    _m("sdo.block.download_crc_unchecked", f"{_SDO}._block_download_end",
       "if transfer.crc and crc16_ccitt(data) != request.crc:", "if False:",
       "block download accepts data whose CRC does not match (0x05040004 expected)",
       "sdo.abort.crc"),
    _m("sdo.expedited.size_indicated_wrong", "protocols.sdo:_encode_upload_response",
       "unused = _EXPEDITED_MAX - len(data)", "unused = 0",
       "expedited uploads indicate 4 bytes whatever the object's size",
       "sdo.expedited", "od.readable"),
    _m("sdo.block.download_keeps_padding", f"{_SDO}._block_download_end",
       "data = bytes(transfer.buffer[: len(transfer.buffer) - request.unused])",
       "data = bytes(transfer.buffer)",
       "block download keeps the padding of the last segment (the end frame's n ignored)",
       "sdo.block_download"),
    # -- NMT: states, addressing, the two resets and their object ranges ------
    _m("nmt.reset_communication.resets_application", f"{_NODE}._reset_communication",
       "self.od.reset(0x1000, _COMM_END)", "self.od.reset()",
       "reset communication also restores 0x2000-0x9FFF (only 0x1000-0x1FFF)",
       "nmt.reset_communication", whole_suite=True),
    _m("nmt.reset_communication.keeps_communication", f"{_NODE}._reset_communication",
       "self.od.reset(0x1000, _COMM_END)", "self.od.reset(0x1000, 0x1000)",
       "reset communication leaves 0x1001-0x1FFF as written",
       "nmt.reset_communication", whole_suite=True),
    _m("nmt.reset_node.keeps_application", f"{_NODE}._reset_node",
       "self.od.reset()", "self.od.reset(0x1000, _COMM_END)",
       "reset node restores 0x1000-0x1FFF only, not 0x2000-0x9FFF",
       "nmt.reset_node", whole_suite=True),
    _m("nmt.reset_node.keeps_manufacturer", f"{_NODE}._reset_node",
       "self.od.reset()", "self.od.reset(0x6000)",
       "reset node restores the profile area 0x6000-0x9FFF but not 0x2000-0x5FFF",
       "nmt.reset_node", whole_suite=True),
    _m("nmt.broadcast_ignored", f"{_NODE}._on_nmt",
       "if target not in (0, self.node_id):", "if target != self.node_id:",
       "NMT commands to all nodes (node id 0) are ignored",
       "nmt.addressing"),
    _m("nmt.other_node_obeyed", f"{_NODE}._on_nmt",
       "if target not in (0, self.node_id):", "if target > 127:",
       "NMT commands for other nodes are obeyed",
       "nmt.addressing"),
    _m("nmt.sdo_in_stopped", f"{_NODE}._on_sdo",
       "if self.nmt_state == NmtState.STOPPED:", "if False:",
       "SDO requests are answered in STOPPED",
       "nmt.stopped_no_sdo"),
    _m("nmt.tpdo_in_pre_operational", f"{_NODE}._on_sync",
       "operational = self.nmt_state == _OPERATIONAL",
       "operational = self.nmt_state != NmtState.STOPPED",
       "PDOs move in PRE-OPERATIONAL too",
       "nmt.pdo_only_operational"),
    _m("nmt.heartbeat_hides_stopped", f"{_NODE}._timers",
       "nmt.encode_heartbeat(self.nmt_state)",
       "nmt.encode_heartbeat(NmtState.PRE_OPERATIONAL if self.nmt_state == NmtState.STOPPED "
       "else self.nmt_state)",
       "the heartbeat reports STOPPED as PRE-OPERATIONAL (0x7F, not 0x04)",
       "nmt.states"),
    _m("nmt.boot_into_operational", f"{_NODE}._reset_communication",
       "self.nmt_state = NmtState.PRE_OPERATIONAL", "self.nmt_state = NmtState.OPERATIONAL",
       "after boot-up the node is OPERATIONAL, not PRE-OPERATIONAL",
       "nmt.boot_up", whole_suite=True),
    _m("nmt.reset_keeps_counts", f"{_OD}.reset",
       "for item in obj:\n                item.value = item.default",
       "for item in obj:\n                if item.sub:\n"
       "                    item.value = item.default",
       "the resets restore every sub-entry but sub0 (a cleared PDO mapping count stays 0)",
       "pdo.default_mapping", needs=("SDO",)),
    _m("nmt.power_on_heartbeat", f"{_NODE}._set_power_on_values",
       "(0x1017, 0): heartbeat_ms,", "(0x1017, 0): 2 * heartbeat_ms,",
       "the power-on value of 0x1017 is twice the configured heartbeat (not the EDS default)",
       "od.comm_defaults", whole_suite=True),
    # -- SYNC ------------------------------------------------------------------
    _m("sync.rpdo_acts_on_reception", f"{_NODE}._rpdo_handler",
       "if rp.synchronous:", "if False:",
       "a synchronous RPDO acts on reception, not at the next SYNC",
       "sync.rpdo_at_next_sync"),
    _m("sync.cob_id_not_followed", f"{_NODE}._w_sync_cob_id",
       "self._sync_id = cid", "self._sync_id = self._sync_id",
       "a new SYNC COB-ID in 0x1005 is stored but not consumed",
       "sync.cob_id_change"),
    _m("sync.tpdo_twice", f"{_NODE}._on_sync",
       "out.append((tp.cob_id, tp.sample()))", "out += [(tp.cob_id, tp.sample())] * 2",
       "a cyclic TPDO (type 1) is sent twice per SYNC",
       "sync.tpdo_on_every_sync"),
    _m("sync.tpdo_previous_sample", f"{_NODE}._on_sync",
       "self._sampled_status = None\n    self._sampled_status = self.statusword",
       "self._sampled_status = None\n    fresh = self.statusword\n"
       "    self._sampled_status = self.__dict__.get('_stale_status', fresh)\n"
       "    self._stale_status = fresh",
       "TPDOs carry the statusword of the previous SYNC (double buffer swapped late)",
       "sync.tpdo_sampled_at_sync"),
    _m("sync.restricted_cob_id", f"{_NODE}._w_sync_cob_id",
       "if (cid in pdo_engine.RESTRICTED_IDS or cid in pdo_ids",
       "if (cid in pdo_ids",
       "0x1005 takes a CAN-ID CiA 301 restricts (e.g. 0x07F)",
       "sync.cob_id_restricted"),
    # -- PDO (few, by name: re-point after a change of the PDO engine) -------
    _m("pdo.transmission_type_n", "drive_emulator.pdo_engine:Tpdo.on_sync",
       "if self.sync_count < tt:", "if self.sync_count <= tt:",
       "transmission type n sends at every (n+1)-th SYNC",
       "pdo.transmission_type_n"),
    _m("pdo.transmission_type_0", "drive_emulator.pdo_engine:Tpdo.on_sync",
       "if data == self.last_data:", "if data is None:",
       "transmission type 0 sends at every SYNC, changed or not",
       "pdo.transmission_type_0"),
    _m("pdo.event_timer_units", "drive_emulator.pdo_engine:compile_tpdo",
       "_int(od.get(comm, 5)) * 1e-3", "_int(od.get(comm, 5)) * 2e-3",
       "the TPDO event timer runs at twice the period written to sub5",
       "pdo.event_timer"),
    _m("pdo.inhibit_time_ignored", "drive_emulator.pdo_engine:Tpdo.on_event",
       "if self.inhibit_s > 0:", "if False:",
       "an event-driven TPDO ignores its inhibit time",
       "pdo.inhibit_time"),
    _m("pdo.map_in_operational_code", f"{_NODE}._w_pdo_map",
       "raise sdo_abort(AbortCode.CANNOT_STORE_DEVICE_STATE)",
       "raise sdo_abort(AbortCode.GENERAL_ERROR)",
       "PDO mapping in OPERATIONAL refused with 0x08000000, not 0x08000022 (the device state)",
       "sdo.abort.device_state"),
    _m("pdo.map_entry_with_count_set", f"{_OD}._check_pdo_map",
       "if count != 0:", "if count is None:",
       "mapping entries accept writes while sub0 is not 0 (CiA 301 procedure step 2 skipped)",
       "pdo.map_only_when_invalid"),
    _m("pdo.enable_not_applied", f"{_NODE}._w_pdo_comm",
       "    self._recompile(tpdo, number)",
       "    if entry.sub != 1:\n        self._recompile(tpdo, number)",
       "a PDO made valid again (COB-ID bit 31 cleared) stays disabled until the next reset",
       "pdo.remap_tpdo", "pdo.remap_rpdo"),
    _m("pdo.restricted_cob_ids", "drive_emulator.pdo_engine:check_cob_id",
       "if cid in RESTRICTED_IDS or cid in own:", "if cid in own:",
       "a PDO may take a COB-ID CiA 301 restricts (heartbeat, SDO)",
       "pdo.cob_id_rules"),
    # -- heartbeat -------------------------------------------------------------
    _m("heartbeat.period_units", f"{_NODE}._w_heartbeat",
       "_int(entry.value) / 1000.0", "_int(entry.value) / 800.0",
       "the producer heartbeat comes every 1.25 x 0x1017 ms",
       "heartbeat.producer_period"),
    _m("heartbeat.zero_not_off", f"{_NODE}._w_heartbeat",
       "_int(entry.value) / 1000.0", "(_int(entry.value) or 100) / 1000.0",
       "0x1017 = 0 does not switch the producer off",
       "heartbeat.producer_off"),
    _m("heartbeat.consumer_not_rearmed", f"{_NODE}._on_consumed_heartbeat",
       "self._consumer_deadline_s = self.now_s + self._consumer[1]",
       "if math.isinf(self._consumer_deadline_s):\n"
       "        self._consumer_deadline_s = self.now_s + self._consumer[1]",
       "the consumer timer starts at the first heartbeat and is not re-armed by the next",
       "heartbeat.consumer"),
    _m("heartbeat.loss_no_fault", f"{_NODE}._heartbeat_lost",
       "self._fault(emcy.HEARTBEAT_ERROR)", "self._emergency(emcy.HEARTBEAT_ERROR)",
       "heartbeat loss sends the EMCY but starts no CiA 402 fault reaction",
       "heartbeat.consumer", "cia402.fault"),
    # -- EMCY, 0x1001, 0x1003 --------------------------------------------------
    _m("emcy.history_not_recorded", f"{_NODE}._emergency",
       "push_error_history(self.od, error_code)", "pass",
       "errors are not recorded in 0x1003",
       "emcy.on_error", "emcy.error_history", "heartbeat.consumer"),
    _m("emcy.history_oldest_first", "protocols.od:push_error_history",
       "    for sub in range(depth, 1, -1):\n"
       "        obj.entries[sub].value = obj.entries[sub - 1].value\n"
       "    od.set(_ERROR_FIELD, 1, code)\n"
       "    count = obj.entries[0].value\n",
       "    count = obj.entries[0].value\n"
       "    assert isinstance(count, int)\n"
       "    od.set(_ERROR_FIELD, min(count + 1, depth), code)\n",
       "0x1003 appends the newest error after the older ones (newest must be sub1)",
       "emcy.error_history"),
    _m("emcy.register_not_cleared", f"{_NODE}._clear_errors",
       "self.error_register = 0", "pass",
       "a fault reset leaves 0x1001 set",
       "emcy.on_error"),
    _m("emcy.no_error_reset_message", f"{_NODE}._clear_errors",
       "self._send_emcy(emcy.ERROR_RESET)", "pass",
       "a fault reset sends no EMCY 0x0000",
       "emcy.on_error"),
    _m("emcy.register_class_bit", "protocols.emcy:register_bits",
       "bits |= ER_COMMUNICATION", "bits |= ER_MANUFACTURER",
       "communication errors (0x8xxx) set bit 7 of 0x1001, not bit 4",
       "emcy.on_error", "heartbeat.consumer"),
    _m("emcy.history_clear_accepts_any", f"{_OD}._check_rules",
       "sub == 0 and value != 0:", "sub == 0 and value > 1:",
       "0x1003:0 accepts 1 (only 0 may be written)",
       "emcy.error_history"),
    _m("emcy.rpdo_length_code", f"{_NODE}._rpdo_handler",
       "self._emergency(emcy.PDO_LENGTH)", "self._emergency(emcy.PDO_LENGTH_EXCEEDED)",
       "an RPDO of the wrong length gives EMCY 0x8220, not 0x8210",
       "emcy.on_error", "pdo.remap_rpdo"),
    _m("emcy.warning_bit", f"{_NODE}.statusword",
       "if self.error_register:", "if False:",
       "a pending error does not set statusword bit 7 (warning)",
       "emcy.on_error"),
    _m("emcy.generic_bit_missing", f"{_NODE}._emergency",
       "emcy.ER_GENERIC | emcy.register_bits(error_code)",
       "emcy.register_bits(error_code) & ~emcy.ER_GENERIC",
       "an error leaves bit 0 (generic error) of 0x1001 and of the EMCY clear",
       "emcy.on_error", "heartbeat.consumer"),
    _m("emcy.restricted_cob_id", f"{_NODE}._w_emcy_cob_id",
       "if valid and (cid in pdo_engine.RESTRICTED_IDS\n                  or ",
       "if valid and (",
       "0x1014 takes a CAN-ID CiA 301 restricts",
       "emcy.cob_id_rules"),
    _m("emcy.inhibit_time_ignored", f"{_NODE}._release_emcy",
       "self._emcy_next_s = now + self._emcy_inhibit_s", "self._emcy_next_s = now",
       "EMCY frames ignore the inhibit time 0x1015: one per error in a flood",
       "emcy.inhibit_time"),
    # -- CiA 402 ---------------------------------------------------------------
    _m("cia402.statusword.remote_bit", f"{_NODE}.statusword",
       "word = _STATE_WORD[state]", "word = _STATE_WORD[state] & ~cia402.SW_REMOTE",
       "statusword bit 9 (remote) clear although the controlword is obeyed",
       "cia402.objects"),
    _m("cia402.mode_display_unsigned", f"{_NODE}._install_hooks",
       "(0x6061, 0): lambda: int(self.drive.mode),",
       "(0x6061, 0): lambda: max(0, int(self.drive.mode)),",
       "0x6061 shows the manufacturer mode -1 as 0",
       "cia402.modes"),
    _m("cia402.statusword.switched_on_voltage", "protocols.cia402:statusword_bits",
       "State.SWITCHED_ON,\n        State.OPERATION_ENABLED,", "State.OPERATION_ENABLED,",
       "statusword bit 4 (voltage enabled) clear in SWITCHED ON",
       "cia402.enable"),
    _m("cia402.statusword.quick_stop_bit", "protocols.cia402:statusword_bits",
       "if state in (State.FAULT_REACTION_ACTIVE, State.FAULT):",
       "if state in (State.FAULT_REACTION_ACTIVE, State.FAULT, State.QUICK_STOP_ACTIVE):",
       "statusword bit 5 stays set in QUICK STOP ACTIVE (reads as OPERATION ENABLED)",
       "cia402.quick_stop"),
    _m("cia402.transition_12_never", f"{_SM}.quick_stop_done",
       "self.quick_stop_option >= 5", "self.quick_stop_option >= 1",
       "quick stop options 1-4 stay in QUICK STOP ACTIVE (no transition 12)",
       "cia402.quick_stop"),
    _m("cia402.quick_stop_option_6_leaves", f"{_SM}.quick_stop_done",
       "self.quick_stop_option >= 5", "self.quick_stop_option >= 9",
       "quick stop options 5-8 end in SWITCH ON DISABLED instead of staying",
       "cia402.quick_stop", "cia402.mode_when_allowed"),
    _m("cia402.transition_9_missing", f"{_SM}.on_controlword",
       "if row.number == 16 and", "if row.number == 9:\n"
       "                continue\n"
       "            if row.number == 16 and",
       "disable voltage in OPERATION ENABLED is ignored (transition 9)",
       "cia402.disable"),
    _m("cia402.transition_7_quick_stop_missing", f"{_SM}.on_controlword",
       "if row.number == 16 and", "if row.number == 7 and row.command == CMD_QUICK_STOP:\n"
       "                continue\n"
       "            if row.number == 16 and",
       "quick stop in READY TO SWITCH ON is ignored (transition 7)",
       "cia402.disable"),
    _m("cia402.enable_from_any_state", f"{_SM}.on_controlword",
       "if row.source == self.state and row.command",
       "if (row.source == self.state or row.number == 4) and row.command",
       "enable operation takes transition 4 from any state (also SWITCH ON DISABLED)",
       "cia402.invalid_command"),
    _m("cia402.fault_reaction_never_ends", f"{_DRIVE}.end_reactions",
       "if standstill or cia402.fault_reaction_ramp", "if False and cia402.fault_reaction_ramp",
       "FAULT REACTION ACTIVE never ends in FAULT (no transition 13)",
       "cia402.fault", "heartbeat.consumer"),
    _m("cia402.mode_change_while_braking", f"{_DRIVE}._apply_mode",
       "if self.requested_mode == self.mode or self.braking:",
       "if self.requested_mode == self.mode:",
       "a mode change is taken during a quick stop",
       "cia402.mode_when_allowed"),
    _m("cia402.halt_target_reached", f"{_DRIVE}.target_reached",
       "if self.last_controlword & cia402.CW_HALT:\n        return standstill",
       "if self.last_controlword & cia402.CW_HALT:\n        return False",
       "halted at standstill without target reached (bit 10)",
       "cia402.halt"),
    _m("cia402.internal_limit_bit", f"{_NODE}.statusword",
       "word |= cia402.SW_INTERNAL_LIMIT", "pass",
       "a clamped torque does not set statusword bit 11 (internal limit active)",
       "cia402.mode_cst"),
    _m("cia402.max_torque_ignored", f"{_NODE}._w_max_torque",
       "self.axis.max_torque_nm = ", "_ = ",
       "0x6072 (max torque) is stored but not applied",
       "cia402.mode_cst"),
    _m("cia402.csv_velocity_actual_scale", f"{_NODE}._sample",
       "velocity = round(delta * per_ts)", "velocity = round(delta * per_ts / 2)",
       "0x606C (velocity actual value) reads half the motor velocity",
       "cia402.mode_csv"),
    _m("cia402.csp_error_sign", f"{_DRIVE}._mode_torque",
       "error_counts = target_position - motor_counts",
       "error_counts = motor_counts - target_position",
       "the CSP position loop feeds back with the wrong sign",
       "cia402.mode_csp"),
    _m("cia402.voltage_polarity", f"{_DRIVE}._voltage_torque",
       "return m.kt_nm_per_a * i_avg", "return -m.kt_nm_per_a * i_avg",
       "the voltage mode drives the motor against the voltage",
       "cia402.mode_voltage"),
)

#: Checks no mutant makes fail, and why: they judge the EDS file, or read a
#: value the EDS fixes and the drive serves as it is.
NOT_REACHED: dict[str, str] = {
    "eds.loads": "judges the EDS file, not the drive",
    "eds.mandatory_objects": "judges the EDS file, not the drive",
    "eds.entries_valid": "judges the EDS file, not the drive",
    "eds.default_mappings": "judges the EDS file, not the drive",
    "eds.canopen_import": "judges the EDS file, not the drive",
    "od.identity": "reads 0x1000 / 0x1018, constants of the EDS the drive serves unchanged",
    "sync.cob_id": "reads 0x1005, the EDS default the drive serves unchanged",
    "emcy.cob_id": "reads 0x1014, the EDS default ($NODEID + 0x80) the drive serves unchanged",
}

BY_NAME: dict[str, Mutant] = {m.name: m for m in MUTANTS}


# ---------------------------------------------------------------------------
# Running the suite against a mutated drive


@dataclass(frozen=True)
class MutantRun:
    """``hilbench conformance`` against one (mutated) drive process.

    Attributes
    ----------
    name : str
        The mutant (or :data:`NO_MUTANT`).
    only : tuple of str
        The categories run (``--only``); empty: the whole suite.
    returncode : int or None
        Exit code of ``hilbench conformance``; None if it did not run to its end.
    checks : int
        Test cases in its JUnit report.
    failed : frozenset of str
        Names of the checks that failed.
    drive_alive : bool
        The drive process was still running when the suite ended.
    duration_s : float
        Wall time of the suite run (s).
    output : str
        The suite's table and messages, the drive log's last lines.
    """

    name: str
    only: tuple[str, ...]
    returncode: int | None
    checks: int
    failed: frozenset[str]
    drive_alive: bool
    duration_s: float
    output: str


def categories_to_run(name: str, whole: bool = False) -> tuple[str, ...]:
    """The suite categories a mutant's run needs (empty: all of them).

    The suite resets the node (NMT reset node, boot-up awaited) at the start
    of every category, so the checks of a category meet the same freshly
    reset node whether the categories before ran or not: running only the
    categories of :attr:`Mutant.caught_by` runs those checks exactly as the
    whole suite does. That does not hold for a bug in the reset or the
    power-on values themselves (:attr:`Mutant.whole_suite`), nor for the
    unmutated drive, which must pass everything: those run the whole suite,
    as does every mutant with ``whole``. A bug that shows only after another
    category's checks names that category in :attr:`Mutant.needs`.
    """
    from bench.conformance import CATEGORIES, all_checks

    mutant = BY_NAME.get(name)
    if whole or mutant is None or mutant.whole_suite:
        return ()
    category = {c.name: c.category for c in all_checks()}
    wanted = {category[c] for c in mutant.caught_by} | set(mutant.needs)
    return tuple(c for c in CATEGORIES if c in wanted)


#: ``hilbench conformance ARGS`` as ``python -c _SUITE_MAIN conformance ARGS``.
_SUITE_MAIN = ("import sys; from bench.cli import main; "
               "sys.exit(main(sys.argv[1:], ('conformance',)))")


def run_mutant(name: str, workdir: Path, node_id: int = 1, only: tuple[str, ...] = (),
               timeout_s: float = 240.0) -> MutantRun:
    """Start a broker and the drive with mutant ``name`` on a private embedded-bus
    channel, run ``hilbench conformance --no-emulator`` against it (the
    categories ``only``, or all), stop both.

    Raises
    ------
    protocols.errors.PeerLostError
        The drive process exited before it booted (e.g. the patch did not apply:
        its log says why).
    """
    import xml.etree.ElementTree as ET

    from bench.config import BusConfig
    from bench.conformance.emulator import emulator_args, wait_for_boot
    from bench.embedded_bus import BrokerConfig, BrokerProcess
    from bench.lifeline import child_env

    workdir.mkdir(parents=True, exist_ok=True)
    channel = f"mut{os.getpid()}{''.join(c for c in name if c.isalnum())[:40]}"
    bus = BusConfig(interface="hilbench", channel=channel)
    # The suite's own emulator command line, with the launcher in front.
    drive_cmd = emulator_args(bus, node_id)
    assert drive_cmd[1:3] == ["-m", "drive_emulator"], drive_cmd
    drive_cmd[1:3] = ["-m", "tests.mutants", name]
    # Both children die with this process (a SIGTERM'd pytest takes them along),
    # and import this checkout first.
    env = child_env()
    log_path = workdir / "drive.log"
    junit = workdir / "conformance.xml"
    # hilbench's main with its conformance command alone: the same command, without the
    # parsers of the others (``run``'s imports the design tools, seconds of CPU per start).
    suite_cmd = [sys.executable, "-c", _SUITE_MAIN, "conformance", "--no-emulator",
                 *bus.to_args(), "--node", str(node_id), "--junit", str(junit)]
    for category in only:
        suite_cmd += ["--only", category]
    returncode: int | None = None
    broker = BrokerConfig(channel=channel, bitrate=bus.bitrate,
                          data_bitrate=bus.data_bitrate if bus.fd else None)
    with BrokerProcess(broker), open(log_path, "wb") as log:
        drive = subprocess.Popen(drive_cmd, env=env, cwd=ROOT, stdout=log,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            probe = bus.open()
            try:
                wait_for_boot(probe, node_id, drive, 30.0, log_path)
            finally:
                probe.shutdown()
            start = time.monotonic()
            try:
                suite = subprocess.run(suite_cmd, env=env, cwd=ROOT, capture_output=True,
                                       text=True, timeout=timeout_s, stdin=subprocess.DEVNULL)
                returncode, output = suite.returncode, suite.stdout + suite.stderr
            except subprocess.TimeoutExpired as err:
                output = f"the suite did not end within {timeout_s:g} s: {err}"
            duration = time.monotonic() - start
            alive = drive.poll() is None
        finally:
            if drive.poll() is None:
                drive.terminate()
            try:
                drive.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                drive.kill()
                drive.wait()
    cases = ET.parse(junit).getroot().findall("testsuite/testcase") if junit.exists() else []
    failed = frozenset(c.get("name", "?") for c in cases
                       if c.find("failure") is not None or c.find("error") is not None)
    tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-10:])
    return MutantRun(name, only, returncode, len(cases), failed, alive, duration,
                     output + "\n-- drive log --\n" + tail)


def run_campaign(names: list[str], workdir: Path, workers: int = 3, whole: bool = False
                 ) -> dict[str, MutantRun | Exception]:
    """:func:`run_mutant` for each name, ``workers`` at a time, each on the
    categories :func:`categories_to_run` gives; a run that could not start
    is reported as its exception in its place."""
    from concurrent.futures import ThreadPoolExecutor

    def one(k: int, name: str) -> MutantRun:
        return run_mutant(name, workdir / f"{k:02d}-{name}",
                          only=categories_to_run(name, whole))

    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mutant") as pool:
        futures = {name: pool.submit(one, k, name) for k, name in enumerate(names)}
    results: dict[str, MutantRun | Exception] = {}
    for name, future in futures.items():
        error = future.exception()
        results[name] = error if isinstance(error, Exception) else future.result()
    return results


def main(argv: list[str] | None = None) -> int:
    """``python -m tests.mutants NAME [drive arguments]``: one mutated drive process."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m tests.mutants",
        description="Run the drive emulator with one deliberate bug (or 'none').")
    parser.add_argument("mutant", help=f"a mutant name, or {NO_MUTANT!r}")
    parser.add_argument("drive_args", nargs=argparse.REMAINDER,
                        help="the arguments of python -m drive_emulator")
    args = parser.parse_args(argv)
    if args.mutant != NO_MUTANT:
        mutant = BY_NAME.get(args.mutant)
        if mutant is None:
            print(f"error: no mutant {args.mutant!r}", file=sys.stderr)
            return EXIT_USAGE
        try:
            mutant.apply()
        except MutantError as err:
            print(f"error: {err}", file=sys.stderr)
            return EXIT_STALE
    # Imported after the patch, so that tables the drive builds at import
    # time (statusword bits per state) are built by the mutated functions.
    from drive_emulator.__main__ import main as drive_main

    return drive_main(args.drive_args)


if __name__ == "__main__":
    sys.exit(main())
