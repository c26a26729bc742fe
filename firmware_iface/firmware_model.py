"""The elbow-controller firmware as a pure state machine (time passed in, seconds).

It is what the reference firmware does (``docs/firmware_protocol.md``, "Node behaviour"):
validate, apply or NAK commands; slew each channel to its target at its rate limit; hold and
flag WATCHDOG when the host is silent for ``WATCHDOG_S``; latch ESTOP. The servo turns toward
the pulse of the slewed command at the board's servo speed; the potentiometer reads the shaft
through the board's own pot band (``BoardPhysics``: the hardware, not the CONFIG), with noise and
12-bit quantisation, and the node converts that reading with the calibration it was sent, as the
firmware does: a wrong ``adc`` band reads wrong angles here as on a board.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass

from firmware_iface.board_physics import ADC_MAX_COUNT, BoardPhysics
from firmware_iface.calibration import ChannelCalibration
from firmware_iface.codec import FrameError
from firmware_iface.messages import (
    Ack,
    Config,
    Estop,
    Heartbeat,
    Nak,
    Packet,
    Ping,
    Pong,
    SetAngles,
    State,
)
from firmware_iface.protocol import (
    BROADCAST_NODE,
    INT16_MAX,
    INT16_MIN,
    NO_CHANNEL,
    PROTOCOL_VERSION,
    WATCHDOG_S,
    ErrorCode,
    MsgType,
    StatusFlag,
    rad_to_units,
)
from planner.errors import BadInput

POT_FAULT_MARGIN = 100  # counts outside the calibrated band that raise POT_FAULT


@dataclass(frozen=True)
class AppliedTargets:
    """One SET_ANGLES the node applied: when (s), its seq and targets (1e-4 rad units)."""

    t: float
    seq: int
    targets: tuple[int, ...]


class _Channel:
    """Mutable state of one servo channel (rad; the shaft in pulse-equivalent us)."""

    def __init__(self, position_rad: float, shaft_us: float) -> None:
        self.cal: ChannelCalibration | None = None
        self.target: float | None = None
        self.commanded = position_rad
        self.position = position_rad
        self.shaft_us = shaft_us  # where the servo is, as the pulse that drives it there


class FirmwareNode:
    """One ESP32-C3 node: ``handle`` frames, ``tick`` the control loop, read ``state``."""

    def __init__(self, node_id: int, channel_count: int = 2, *, physics: BoardPhysics | None = None,
                 seed: int = 0, initial_angle_rad: float = math.pi / 2,
                 watchdog_s: float = WATCHDOG_S, applied_log: int = 100_000) -> None:
        self.node_id = node_id
        self.channel_count = channel_count
        self.physics = BoardPhysics() if physics is None else physics
        self.watchdog_s = watchdog_s
        self._rng = random.Random(seed)
        self._ch = [_Channel(initial_angle_rad, self.physics.start_us) for _ in range(channel_count)]
        self._estop = False
        self._watchdog = False
        self._last_contact: float | None = None
        self._last_tick: float | None = None
        self._seq = 0
        self._target_valid = False
        self.watchdog_trips = 0
        self.applied: deque[AppliedTargets] = deque(maxlen=applied_log)
        self.frames_in = 0
        self.naks_sent = 0

    # --- inputs ------------------------------------------------------------------------------
    def handle(self, item: Packet | FrameError, now: float) -> list[Packet]:
        """Replies to one decoded frame or frame error."""
        if isinstance(item, FrameError):
            if not item.kind.trusted_header:
                return [self._nak(0, 0, ErrorCode.BAD_CRC)]
            if item.node not in (self.node_id, BROADCAST_NODE):
                return []
            return [self._nak(item.msg_type or 0, item.seq or 0, item.kind.nak_code)]
        if item.node not in (self.node_id, BROADCAST_NODE):
            return []
        self.frames_in += 1
        msg = item.message
        if isinstance(msg, Ping):
            return [self._reply(Pong(PROTOCOL_VERSION, self.node_id, self.channel_count))]
        if isinstance(msg, Heartbeat):
            self._contact(now)
            return []
        if isinstance(msg, SetAngles):
            self._contact(now)
            return [self._set_angles(msg, now)]
        if isinstance(msg, Config):
            return [self._config(msg)]
        if isinstance(msg, Estop):
            self._estop = msg.engage
            if msg.engage:
                self._hold()
            return [self._reply(Ack(int(MsgType.ESTOP), msg.seq))]
        return []  # node -> host types are ignored

    def tick(self, now: float) -> None:
        """Advance the control loop to ``now`` (s): slew, servo motion, watchdog."""
        dt = 0.0 if self._last_tick is None else max(0.0, now - self._last_tick)
        self._last_tick = now
        silent = self._last_contact is None or now - self._last_contact > self.watchdog_s
        if silent and not self._watchdog:
            self._watchdog = True  # also at boot, before the host ever spoke
            if self._last_contact is not None:
                self.watchdog_trips += 1
            self._hold()
        for ch in self._ch:
            if ch.cal is None or ch.target is None:
                continue
            step = ch.cal.rate_limit_rad_s * dt
            err = ch.target - ch.commanded
            ch.commanded = ch.target if abs(err) <= step else ch.commanded + math.copysign(step, err)
            ch.position = ch.commanded
            ch.shaft_us = self.physics.servo_step_us(ch.shaft_us, ch.cal.pulse_from_angle(ch.commanded), dt)

    # --- outputs -----------------------------------------------------------------------------
    @property
    def flags(self) -> StatusFlag:
        f = StatusFlag.NONE
        if all(ch.cal is not None for ch in self._ch):
            f |= StatusFlag.CONFIGURED
        if self._watchdog:
            f |= StatusFlag.WATCHDOG
        if self._estop:
            f |= StatusFlag.ESTOP
        if any(ch.target is not None and ch.target != ch.commanded for ch in self._ch):
            f |= StatusFlag.MOVING
        if self._target_valid:
            f |= StatusFlag.TARGET_VALID
        return f

    def state(self) -> Packet:
        """A STATE packet: measured angles through the noisy, quantised potentiometer."""
        flags = self.flags
        angles = []
        for ch in self._ch:
            if ch.cal is None:
                angles.append(0)
                continue
            cal = ch.cal
            adc = math.floor(self.physics.pot_counts(ch.shaft_us))  # the ADC truncates
            if self.physics.noise_counts:
                adc += round(self._rng.gauss(0.0, self.physics.noise_counts))
            adc = min(ADC_MAX_COUNT, max(0, adc))
            lo, hi = sorted((cal.adc_min, cal.adc_max))
            if not lo - POT_FAULT_MARGIN <= adc <= hi + POT_FAULT_MARGIN:
                flags |= StatusFlag.POT_FAULT
            angles.append(min(INT16_MAX, max(INT16_MIN, rad_to_units(cal.angle_from_adc(adc)))))
        return self._reply(State(self._seq, flags, tuple(angles)))

    def positions_rad(self) -> tuple[float, ...]:
        """Commanded angles (rad) the servos follow, without sensor noise (for tests)."""
        return tuple(ch.position for ch in self._ch)

    def targets_rad(self) -> tuple[float | None, ...]:
        """Current targets (rad), ``None`` for a channel without one."""
        return tuple(ch.target for ch in self._ch)

    def calibrations(self) -> tuple[ChannelCalibration | None, ...]:
        return tuple(ch.cal for ch in self._ch)

    # --- internals ---------------------------------------------------------------------------
    def _contact(self, now: float) -> None:
        self._last_contact = now
        self._watchdog = False

    def _hold(self) -> None:
        for ch in self._ch:
            if ch.target is not None:
                ch.target = ch.commanded

    def _set_angles(self, msg: SetAngles, now: float) -> Packet:
        ref = int(MsgType.SET_ANGLES)
        if len(msg.targets) != self.channel_count:
            return self._nak(ref, msg.seq, ErrorCode.BAD_LENGTH)
        if self._estop:
            return self._nak(ref, msg.seq, ErrorCode.ESTOPPED)
        for k, ch in enumerate(self._ch):
            if ch.cal is None:
                return self._nak(ref, msg.seq, ErrorCode.NOT_CONFIGURED, k)
        for k, (ch, units) in enumerate(zip(self._ch, msg.targets, strict=True)):
            if ch.cal is None or not ch.cal.accepts_units(units):
                return self._nak(ref, msg.seq, ErrorCode.OUT_OF_RANGE, k)
        for ch, rad in zip(self._ch, msg.targets_rad, strict=True):
            ch.target = rad
        self._seq = msg.seq
        self._target_valid = True
        self.applied.append(AppliedTargets(now, msg.seq, msg.targets))
        return self._reply(Ack(ref, msg.seq))

    def _config(self, msg: Config) -> Packet:
        ref = int(MsgType.CONFIG)
        if msg.channel >= self.channel_count:
            return self._nak(ref, msg.seq, ErrorCode.OUT_OF_RANGE, msg.channel)
        try:
            cal = ChannelCalibration.from_config(msg, name=f"node {self.node_id} channel {msg.channel}")
        except BadInput:
            return self._nak(ref, msg.seq, ErrorCode.OUT_OF_RANGE, msg.channel)
        ch = self._ch[msg.channel]
        if ch.target is not None and not cal.accepts_units(rad_to_units(ch.commanded)):
            return self._nak(ref, msg.seq, ErrorCode.OUT_OF_RANGE, msg.channel)
        ch.cal = cal
        return self._reply(Ack(ref, msg.seq))

    def _reply(self, msg) -> Packet:
        return Packet(self.node_id, msg)

    def _nak(self, ref: int, seq: int, code: ErrorCode, channel: int = NO_CHANNEL) -> Packet:
        self.naks_sent += 1
        return self._reply(Nak(ref, seq, code, channel))
