"""MotorCommand validation, counter supervision, timeout and safe state.

The clock is injected: every method that needs time takes ``now`` (float seconds, any
monotonic origin); nothing in here reads a clock.

Validation order of one frame (the first failing check is the reason, counted once):

1. ``WRONG_ID`` (only :meth:`CommandValidator.validate`, which is given a frame id);
2. ``WRONG_LENGTH``: DLC (and ``len(data)``) must be the DBC length, 8;
3. ``BAD_CHECKSUM``: CRC-8 SAE J1850 over bytes 0..6 must equal byte 7;
4. AliveCounter against the reference counter ``ref``: ``delta = (counter - ref) % 16``;
   ``delta == 0`` is ``COUNTER_REPEAT``, ``delta > max_delta_counter`` (default 1, so a jump
   of 2 is an error) is ``COUNTER_JUMP``. Every frame that passed 2 and 3 becomes the new
   reference, accepted or not, so the frame after a counter error re-synchronises; a stuck
   counter is rejected forever. With no reference (start-up, after a timeout) any counter
   is taken;
5. ``NON_FINITE`` / ``OUT_OF_RANGE``: TorqueRequest and SpeedRequest must be finite and
   within ``torque_limit_nm`` / ``speed_limit_rpm`` (magnitudes; default: the DBC range),
   ControlMode must be a value of the DBC value table (Off, Torque, Speed).

A rejected frame never changes the command.
"""

from __future__ import annotations

import enum
import logging
import math
from typing import NamedTuple

from bevhil.canio.codec import Codec, Reason
from bevhil.node.quantities import Fault, Mode
from bevhil.units import RAD_S_PER_RPM

__all__ = [
    "Reason",
    "Mode",
    "MonitorState",
    "Fault",
    "MotorCommand",
    "CommandValidator",
    "CommandMonitor",
    "REASON_FAULT",
]

log = logging.getLogger(__name__)

_COUNTER_MOD = 16
_TIME_EPS = 1e-9  # s; makes "now >= deadline" robust to float sums of the tick period


class MonitorState(enum.IntEnum):
    """Command-side state; values equal PlantState in the DBC (Init=0 and Fault=4 are the
    loop's)."""

    READY = 1
    RUNNING = 2
    SAFE_STATE = 3


#: Which fault flag a rejection sets.
REASON_FAULT: dict[Reason, Fault] = {
    Reason.OK: Fault.NONE,
    Reason.WRONG_LENGTH: Fault.CHECKSUM_ERROR,
    Reason.BAD_CHECKSUM: Fault.CHECKSUM_ERROR,
    Reason.COUNTER_REPEAT: Fault.COUNTER_ERROR,
    Reason.COUNTER_JUMP: Fault.COUNTER_ERROR,
    Reason.OUT_OF_RANGE: Fault.OUT_OF_RANGE,
    Reason.NON_FINITE: Fault.OUT_OF_RANGE,
    Reason.WRONG_ID: Fault.NONE,
}
_FAULT_OF = tuple(int(REASON_FAULT[r]) for r in Reason)
_TIMEOUT = int(Fault.COMMAND_TIMEOUT)


class MotorCommand(NamedTuple):
    """One motor command: mode, torque at the shaft (N*m), speed (rpm), enable, counter."""

    mode: int
    torque_nm: float
    speed_rpm: float
    enable: bool
    counter: int

    @property
    def speed_rad_s(self) -> float:
        """SpeedRequest in rad/s (SI, what the plant kernels use)."""
        return self.speed_rpm * RAD_S_PER_RPM

    @property
    def active(self) -> bool:
        """True if the command asks for power: Enable=1 and mode Torque or Speed."""
        return bool(self.enable) and self.mode != Mode.OFF


class CommandValidator:
    """Stateless-per-frame checks plus the AliveCounter reference (see module docstring).

    ``counts`` is ``{reason name: frames}`` for every :class:`Reason`, OK included.
    """

    def __init__(self, codec: Codec, *, torque_limit_nm: float | None = None,
                 speed_limit_rpm: float | None = None, max_delta_counter: int = 1):
        if not 1 <= max_delta_counter < _COUNTER_MOD:
            raise ValueError(f"max_delta_counter: expected 1..{_COUNTER_MOD - 1}, "
                             f"but got {max_delta_counter}")
        self.codec = codec
        t_lo, t_hi = codec.command_ranges["TorqueRequest"]
        s_lo, s_hi = codec.command_ranges["SpeedRequest"]
        self.torque_limit_nm = (max(abs(t_lo), abs(t_hi)) if torque_limit_nm is None
                                else float(torque_limit_nm))
        self.speed_limit_rpm = (max(abs(s_lo), abs(s_hi)) if speed_limit_rpm is None
                                else float(speed_limit_rpm))
        for what, v in (("torque_limit_nm", self.torque_limit_nm),
                        ("speed_limit_rpm", self.speed_limit_rpm)):
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{what}: expected a finite value >= 0, but got {v}")
        self.max_delta_counter = int(max_delta_counter)
        self.frame_id = codec.command_frame_id
        self.dlc = codec.command_dlc
        self._modes = codec.control_modes
        #: Reference AliveCounter (None: the next frame's counter is taken as is).
        self.ref_counter: int | None = None
        self._counts = [0] * len(Reason)

    @property
    def counts(self) -> dict[str, int]:
        return {r.name: self._counts[r] for r in Reason}

    def reset_counts(self) -> None:
        self._counts = [0] * len(Reason)

    def resync(self) -> None:
        """Forget the reference counter (the next valid frame sets it without error)."""
        self.ref_counter = None

    def check_values(self, torque_nm: float, speed_rpm: float, mode: int) -> Reason:
        """``OK``, ``NON_FINITE`` or ``OUT_OF_RANGE`` for decoded request values (not counted)."""
        if not (math.isfinite(torque_nm) and math.isfinite(speed_rpm)):
            return Reason.NON_FINITE
        if (abs(torque_nm) > self.torque_limit_nm or abs(speed_rpm) > self.speed_limit_rpm
                or mode not in self._modes):
            return Reason.OUT_OF_RANGE
        return Reason.OK

    def check(self, dlc: int, data: bytes | bytearray) -> tuple[Reason, MotorCommand | None]:
        """Validate one MotorCommand payload; counts the reason, returns it and the command
        (None unless OK)."""
        if dlc != self.dlc:
            reason = Reason.WRONG_LENGTH
        else:
            reason, values = self.codec.decode_command(data)
        if reason:
            self._counts[reason] += 1
            return reason, None
        assert values is not None  # Reason.OK comes with the values
        torque, speed, mode, enable, counter = values
        ref = self.ref_counter
        self.ref_counter = counter
        if ref is not None:
            delta = (counter - ref) % _COUNTER_MOD
            if delta == 0:
                self._counts[Reason.COUNTER_REPEAT] += 1
                return Reason.COUNTER_REPEAT, None
            if delta > self.max_delta_counter:
                self._counts[Reason.COUNTER_JUMP] += 1
                return Reason.COUNTER_JUMP, None
        reason = self.check_values(torque, speed, mode)
        self._counts[reason] += 1
        if reason:
            return reason, None
        return Reason.OK, MotorCommand(mode, torque, speed, bool(enable), counter)

    def validate(self, frame_id: int, dlc: int, data: bytes | bytearray) -> Reason:
        """Reason code for one received frame (counted; updates the counter reference)."""
        if frame_id != self.frame_id:
            self._counts[Reason.WRONG_ID] += 1
            return Reason.WRONG_ID
        return self.check(dlc, data)[0]


class CommandMonitor:
    """Supervises MotorCommand reception and gives the plant its effective command.

    Call :meth:`on_frame` for each received MotorCommand and :meth:`update` once per loop
    cycle. Rules:

    * Start: state READY, zero command. The timeout clock starts at the first call of
      :meth:`on_frame`, :meth:`update` or :meth:`reset`.
    * Timeout: at the first ``update(now)`` with ``now >= t_last_valid + timeout_s``
      (1 ns tolerance) the state becomes SAFE_STATE, COMMAND_TIMEOUT is set and the counter
      reference is dropped. With ``update`` every cycle, that is within timeout + one cycle.
    * READY/RUNNING: each valid frame sets the state: RUNNING if Enable=1 and ControlMode is
      Torque or Speed, else READY (zero torque, no fault).
    * Leaving SAFE_STATE: ``recover_count`` consecutive valid frames (any rejected frame
      restarts the count; the first frame after a timeout sets the counter reference, each
      next one must progress by one). On the last of them the state becomes RUNNING or READY
      by the rule above, and COMMAND_TIMEOUT is no longer active.
    * Effective command (:attr:`effective`): the last accepted command in RUNNING; otherwise
      Off, 0 N*m, 0 rpm, Enable 0 (counter: the last accepted one, for the echo).
    * Faults: a rejected frame latches its flag (:data:`REASON_FAULT`); COMMAND_TIMEOUT is
      latched on entering SAFE_STATE and stays active while in it. :meth:`read_faults`
      returns latched | active flags and clears the latched ones: call it once per
      PlantStatus frame, so each event is reported in at least one frame.
    """

    def __init__(self, codec: Codec, *, timeout_s: float = 0.1, recover_count: int = 3,
                 torque_limit_nm: float | None = None, speed_limit_rpm: float | None = None,
                 max_delta_counter: int = 1):
        if not (timeout_s > 0 and math.isfinite(timeout_s)):
            raise ValueError(f"timeout_s: expected a finite value > 0, but got {timeout_s}")
        if recover_count < 1:
            raise ValueError(f"recover_count: expected an integer >= 1, but got {recover_count}")
        self.validator = CommandValidator(codec, torque_limit_nm=torque_limit_nm,
                                          speed_limit_rpm=speed_limit_rpm,
                                          max_delta_counter=max_delta_counter)
        self.timeout_s = float(timeout_s)
        self.recover_count = int(recover_count)
        self.state = MonitorState.READY
        #: Last accepted command (None before the first one).
        self.command: MotorCommand | None = None
        self.effective = MotorCommand(Mode.OFF, 0.0, 0.0, False, 0)
        #: Time of the last valid frame, or of arming the timer (None: not armed yet).
        self.last_valid_time: float | None = None
        self._deadline = math.inf
        self._streak = 0
        self._latched = 0
        self._active = 0

    # -- clock ---------------------------------------------------------------------------
    def reset(self, now: float) -> None:
        """Back to READY with no command, no faults, counter reference dropped, timer armed
        at ``now`` (reason counts are kept)."""
        self.state = MonitorState.READY
        self.command = None
        self.effective = MotorCommand(Mode.OFF, 0.0, 0.0, False, 0)
        self.validator.resync()
        self._streak = 0
        self._latched = 0
        self._active = 0
        self._arm(now)

    def _arm(self, now: float) -> None:
        self.last_valid_time = now
        self._deadline = now + self.timeout_s - _TIME_EPS

    def update(self, now: float) -> MonitorState:
        """Apply the timeout at ``now``; call once per loop cycle. Returns the state."""
        if now >= self._deadline:
            if self.last_valid_time is None:  # pragma: no cover - deadline is inf then
                self._arm(now)
            elif self.state != MonitorState.SAFE_STATE:
                self._enter_safe_state(now)
            else:  # recovery frames too far apart: start over, counter reference too
                self._streak = 0
                self.validator.resync()
        elif self.last_valid_time is None:
            self._arm(now)
        return self.state

    def _enter_safe_state(self, now: float) -> None:
        self.state = MonitorState.SAFE_STATE
        self._latched |= _TIMEOUT
        self._active |= _TIMEOUT
        self._streak = 0
        self.validator.resync()
        self._set_effective()
        # before the first command ever, the safe state is the plant's idle state: not a
        # warning (a silent ECU after commands were flowing is)
        level = logging.WARNING if self.command is not None else logging.INFO
        log.log(level, "MotorCommand timeout: no valid frame for %.3f s (last at %.6f s, "
                "now %.6f s): SafeState", self.timeout_s, self.last_valid_time, now)

    # -- frames --------------------------------------------------------------------------
    def on_frame(self, data: bytes | bytearray, dlc: int, now: float) -> Reason:
        """Handle one received MotorCommand at ``now``; returns the reason code."""
        self.update(now)
        reason, cmd = self.validator.check(dlc, data)
        if reason:
            self._latched |= _FAULT_OF[reason]
            self._streak = 0
            return reason
        assert cmd is not None  # Reason.OK comes with the command
        self.command = cmd
        self._arm(now)
        if self.state == MonitorState.SAFE_STATE:
            self._streak += 1
            if self._streak < self.recover_count:
                self._set_effective()
                return reason
            self._active &= ~_TIMEOUT
            self._streak = 0
            log.info("MotorCommand recovered after %d valid frames", self.recover_count)
        self.state = MonitorState.RUNNING if cmd.active else MonitorState.READY
        self._set_effective()
        return reason

    def _set_effective(self) -> None:
        cmd = self.command
        if self.state == MonitorState.RUNNING and cmd is not None:
            self.effective = cmd
        else:
            counter = cmd.counter if cmd is not None else 0
            if self.effective.mode != Mode.OFF or self.effective.counter != counter:
                self.effective = MotorCommand(Mode.OFF, 0.0, 0.0, False, counter)

    # -- reporting -----------------------------------------------------------------------
    @property
    def faults(self) -> Fault:
        """Latched and active fault flags (not cleared)."""
        return Fault(self._latched | self._active)

    def read_faults(self) -> Fault:
        """Flags for one PlantStatus window; clears the latched ones (active ones stay)."""
        f = self._latched | self._active
        self._latched = 0
        return Fault(f)

    @property
    def counts(self) -> dict[str, int]:
        """Frames per :class:`Reason` name since construction."""
        return self.validator.counts

    @property
    def last_counter(self) -> int:
        """AliveCounter of the last accepted command (0 before any), for CommandCounterEcho."""
        return self.command.counter if self.command is not None else 0
