"""The MCU's rules, in Python: the emulator's twin of ``firmware_bridge/firmware/tdfh_mcu.c``.

Command handling, the command watchdog, the e-stop latch, the ESC-calibration mode, the
encoder-stuck detector, and the flags of the frames the MCU sends. Both implementations run the same
behaviour file (``firmware_bridge/mcu_scenarios.txt``) in the tests, so they cannot drift apart.
The rules are stated in ``tdfh_mcu.h`` and in PROTOCOL.md. ``on_command``, ``on_calib`` and
``tick`` run once per message and once per 1 ms tick of the emulator: scalar code.
"""

from __future__ import annotations

from firmware_bridge import codec


class Mcu:
    """State of one emulated MCU. Times in ms of its own tick counter ``now_ms``."""

    def __init__(self, *, wd_ms: int = 50, enc_stuck_ms: int = 0, status_period_ms: int = 100,
                 servo_center_us: int = 1500, pitch_cpr: int = 4096, yaw_cpr: int = 4096,
                 seed: int = 12345, proto: int = codec.PROTOCOL_VERSION, seq0: int = 0) -> None:
        self.wd_ms = wd_ms
        self.enc_stuck_ms = enc_stuck_ms
        self.status_period_ms = status_period_ms
        self.servo_center_us = servo_center_us
        self.pitch_cpr = pitch_cpr
        self.yaw_cpr = yaw_cpr
        self.proto = proto
        self.rng = seed & 0xFFFFFFFF
        self.now_ms = 0
        self.armed = self.link = self.have_cmd = False
        self.wd_latched = self.estop_latched = self.estop_input = self.arm_refused = False
        self.enc_fault = False
        self.boot = True           # cleared by the first valid disarmed command (the arming edge)
        self.last_cmd_ms = 0
        self.cmd_mr = self.cmd_tr = codec.ESC_ZERO_US
        self.cmd_servo = servo_center_us
        self.cal_state = codec.CAL_OFF
        self.cal_token = 0
        self.cal_deadline_ms = 0
        self.cal_last_ms = 0
        self.cal_mr = self.cal_tr = codec.ESC_ZERO_US
        self.wd_trips = 0          # not wrapped here; the STATUS field wraps at 256
        self.rx_bad = 0
        self.rx_ok = 0
        self.seq = seq0 & 0xFFFF
        self.frame_seq = 0
        self.last_pitch = self.last_yaw = 0
        self.pitch_same = self.yaw_same = 0
        self.out_mr = self.out_tr = codec.ESC_ZERO_US
        self.out_servo = servo_center_us
        self.flags = 0

    def _xorshift(self) -> int:
        x = self.rng or 0x9E3779B9
        x ^= (x << 13) & 0xFFFFFFFF
        x ^= x >> 17
        x ^= (x << 5) & 0xFFFFFFFF
        self.rng = x
        return x

    # ------------------------------------------------------------------ messages
    def on_bad_frame(self) -> None:
        self.rx_bad += 1

    def on_command(self, mr: int, tr: int, servo: int, armed: bool, reserved: int = 0) -> bool:
        """A decoded COMMAND. Returns True when it was valid (it fed the watchdog)."""
        if (reserved or not (codec.ESC_ZERO_US <= mr <= codec.ESC_MAX_US)
                or not (codec.ESC_ZERO_US <= tr <= codec.ESC_MAX_US)
                or not (codec.SERVO_MIN_US <= servo <= codec.SERVO_MAX_US)):
            self.rx_bad += 1
            return False
        self.rx_ok += 1
        self.cmd_mr, self.cmd_tr, self.cmd_servo = mr, tr, servo
        self.have_cmd = True
        self.link = True
        self.last_cmd_ms = self.now_ms
        if not armed:
            self.armed = False
            self.wd_latched = False
            if not self.estop_input:
                self.estop_latched = False
            self.arm_refused = False
            self.enc_fault = False
            self.boot = False
            return True
        if self.boot or self.wd_latched or self.estop_latched or self.estop_input or self.cal_state != codec.CAL_OFF:
            self.cal_state = codec.CAL_OFF
            self.armed = False
            self.arm_refused = True
            return True
        self.armed = True
        return True

    def on_command_payload(self, payload) -> bool:
        _, _seq, mr, tr, word = codec.COMMAND_S.unpack(payload)
        return self.on_command(mr, tr, word & codec.CMD_SERVO_MASK, bool(word & codec.CMD_ARMED),
                               (word & codec.CMD_RESERVED) >> 13)

    def hello(self) -> bytes:
        """The HELLO payload this MCU answers a HELLO_REQ with."""
        return codec.hello_payload(self.proto, self.wd_ms, self.pitch_cpr, self.yaw_cpr)

    def on_calib(self, op: int, arg: int) -> bytes:
        """A CALIB; returns the CALIB_ACK payload."""
        result = codec.CAL_OK
        if op == codec.CAL_ENTER:
            if arg != codec.CAL_MAGIC:
                result = codec.CAL_BAD_MAGIC
            elif self.armed:
                result = codec.CAL_REFUSED_ARMED
            elif self.estop_input or self.estop_latched:
                result = codec.CAL_REFUSED_ESTOP
            else:
                self.cal_token = self._xorshift()
                self.cal_state = codec.CAL_PENDING
                self.cal_deadline_ms = self.now_ms + codec.CAL_CONFIRM_MS
        elif op == codec.CAL_CONFIRM:
            if self.cal_state != codec.CAL_PENDING:
                result = codec.CAL_NOT_ACTIVE
            elif arg != self.cal_token:
                result = codec.CAL_BAD_TOKEN
                self.cal_state = codec.CAL_OFF
            elif self.armed:
                result = codec.CAL_REFUSED_ARMED
            elif self.estop_input or self.estop_latched:
                result = codec.CAL_REFUSED_ESTOP
            else:
                self.cal_state = codec.CAL_ACTIVE
                self.cal_mr = self.cal_tr = codec.ESC_ZERO_US
                self.cal_last_ms = self.now_ms
        elif op == codec.CAL_PULSE:
            mr, tr = arg & 0xFFFF, arg >> 16
            if self.cal_state != codec.CAL_ACTIVE:
                result = codec.CAL_NOT_ACTIVE
            elif not (codec.ESC_ZERO_US <= mr <= codec.ESC_MAX_US and codec.ESC_ZERO_US <= tr <= codec.ESC_MAX_US):
                result = codec.CAL_BAD_PULSE
            else:
                self.cal_mr, self.cal_tr = mr, tr
                self.cal_last_ms = self.now_ms
        elif op == codec.CAL_EXIT:
            self.cal_state = codec.CAL_OFF
        else:
            result = codec.CAL_BAD_OP
        token = 0 if self.cal_state == codec.CAL_OFF else self.cal_token
        return codec.calib_ack_payload(op, result, self.cal_state, token)

    def on_payload(self, payload) -> bytes | None:
        """Any decoded payload from the host; returns the reply payload, if any."""
        t = payload[0]
        if t == codec.COMMAND:
            self.on_command_payload(payload)
            return None
        if t == codec.HELLO_REQ:
            return self.hello()
        if t == codec.CALIB:
            _, op, arg = codec.CALIB_S.unpack(payload)
            return self.on_calib(op, arg)
        self.rx_bad += 1
        return None

    # ------------------------------------------------------------------ the 1 ms tick
    def tick(self, pitch: int, yaw: int, estop_open: bool = False, enc_hw_fault: bool = False) -> int:
        """One tick: latches, watchdog, outputs (``out_*``), and the SENSOR flags (returned)."""
        self.now_ms += 1
        now = self.now_ms
        self.estop_input = bool(estop_open)
        if estop_open:
            self.estop_latched = True
            self.armed = False
            self.cal_state = codec.CAL_OFF
        if self.have_cmd and now - self.last_cmd_ms > self.wd_ms:
            self.link = False
            if self.armed:
                self.armed = False
                self.wd_latched = True
                self.wd_trips += 1
        if self.cal_state == codec.CAL_PENDING and now - self.cal_deadline_ms > 0:
            self.cal_state = codec.CAL_OFF
        if self.cal_state == codec.CAL_ACTIVE and now - self.cal_last_ms > self.wd_ms:
            self.cal_state = codec.CAL_OFF
            self.wd_latched = True
            self.wd_trips += 1
        if self.cal_state == codec.CAL_ACTIVE:
            self.out_mr, self.out_tr, self.out_servo = self.cal_mr, self.cal_tr, self.servo_center_us
        elif self.armed:
            self.out_mr, self.out_tr, self.out_servo = self.cmd_mr, self.cmd_tr, self.cmd_servo
        else:
            self.out_mr = self.out_tr = codec.ESC_ZERO_US
            self.out_servo = (self.cmd_servo if (self.link and not self.wd_latched
                                                 and not self.estop_latched)
                              else self.servo_center_us)
        if enc_hw_fault:
            self.enc_fault = True
        # encoder-stuck detector, on this tick's outputs (driven rotors shake the encoders)
        if self.enc_stuck_ms and (self.out_mr > codec.ESC_ZERO_US or self.out_tr > codec.ESC_ZERO_US):
            self.pitch_same = self.pitch_same + 1 if pitch == self.last_pitch else 0
            self.yaw_same = self.yaw_same + 1 if yaw == self.last_yaw else 0
            if self.pitch_same >= self.enc_stuck_ms or self.yaw_same >= self.enc_stuck_ms:
                self.enc_fault = True
        else:
            self.pitch_same = self.yaw_same = 0
        self.last_pitch = pitch
        self.last_yaw = yaw
        f = 0
        if self.enc_fault:
            f |= codec.F_ENC_FAULT
        if self.estop_latched or self.estop_input:
            f |= codec.F_ESTOP
        if self.wd_latched:
            f |= codec.F_WATCHDOG
        if self.armed:
            f |= codec.F_ARMED
        if self.cal_state == codec.CAL_ACTIVE:
            f |= codec.F_CALIB
        if self.link:
            f |= codec.F_LINK
        if self.arm_refused:
            f |= codec.F_ARM_REFUSED
        if self.boot:
            f |= codec.F_BOOT
        self.flags = f
        self.frame_seq = self.seq          # the SENSOR frame of this tick carries this sequence
        self.seq = (self.seq + 1) & 0xFFFF
        return f

    def status_due(self) -> bool:
        return bool(self.status_period_ms) and self.now_ms % self.status_period_ms == 0

    def status(self) -> bytes:
        s = 0
        if self.wd_latched:
            s |= codec.S_WATCHDOG
        if self.estop_input:
            s |= codec.S_ESTOP_INPUT
        if self.estop_latched:
            s |= codec.S_ESTOP_LATCH
        if self.armed:
            s |= codec.S_ARMED
        if self.cal_state == codec.CAL_ACTIVE:
            s |= codec.S_CALIB
        if self.link:
            s |= codec.S_LINK
        if self.enc_fault:
            s |= codec.S_ENC_FAULT
        fw = codec.FW_VERSION
        return codec.status_payload(fw[0], fw[1], s, self.wd_trips, self.rx_bad, self.rx_ok)

    @property
    def outputs_zero(self) -> bool:
        return self.out_mr == codec.ESC_ZERO_US and self.out_tr == codec.ESC_ZERO_US
