"""The firmware in the loop (SITL): the compiled firmware (``main.c`` on the host board,
``firmware_bridge/firmware/board/sitl/``) is the MCU, and this emulator is the world around it.

Three real links: the firmware's own pty, relayed to the daemon's with the link faults; the world
link, an ``AF_UNIX`` ``SOCK_SEQPACKET`` pair (PWM widths in, encoder counts and board inputs out, one
plant millisecond per datagram, the board-input faults there); and an MCU reset as a restart of the
firmware process. The firmware keeps time; the rules exist once, in C. See docs/hil.md (section "The
firmware in the loop (SITL)").
"""

from __future__ import annotations

import os
import pty
import select
import socket
import struct
import subprocess
import termios
import time
import tty
from pathlib import Path

from firmware_bridge import codec
from hil.emulator import PERIOD_NS, SerialEmulator
from hil.faults import Fault
from hil.fwbuild import BUILD_DIR, CORE_SOURCES, FW_DIR, FirmwareBuildError, build_command, ensure_built

DEFAULT_BINARY = BUILD_DIR / "tdfh-sitl"
BUILD_COMMAND = build_command("sitl")
WORLD_IN = struct.Struct("<iiBBBB")    # pitch, yaw counts, e-stop open, encoder-fault line, kind, 0
WORLD_OUT = struct.Struct("<IHHHHQI")  # tick, main-rotor, tail-rotor, servo widths (us), ticks skipped,
                                       # CLOCK_MONOTONIC ns when the firmware set those widths,
                                       # serial bytes the firmware had received (u32, wrapping)
RATE_BLOCK = 500                       # firmware ticks per block of the tick-rate measurement
ANSWER, INPUTS = 0, 1                  # kinds of world datagram: the answer to a tick, an input change
#: faults that change a board input: the change goes to the firmware at once (a kind-1 datagram), so
#: that its next tick sees it, as a pin read by the real board would be
BOARD_INPUTS = frozenset({"estop", "enc-fault", "freeze", "envelope"})
HOST_BUF_MAX = 4 * codec.MAX_WIRE          # bytes from the host with no delimiter: forwarded as they are


def _read(fd: int) -> bytes:
    """What a non-blocking fd has now (b"" when nothing, or on an error: a pty with no peer)."""
    try:
        return os.read(fd, 4096)
    except OSError:        # BlockingIOError and InterruptedError included
        return b""


def _frames(buf: bytearray):
    """The complete frames at the front of ``buf`` (each with its 0x00 delimiter), taken out of it."""
    while True:
        i = buf.find(0)
        if i < 0:
            return
        frame = bytes(buf[:i + 1])
        del buf[:i + 1]
        yield frame


SitlError = FirmwareBuildError   # the SITL firmware cannot be had or started; the message says what to do


def _sources() -> list[Path]:
    return [FW_DIR / "main.c", FW_DIR / "board" / "board.h", FW_DIR / "board" / "sitl" / "board.c",
            *(FW_DIR / n for n in CORE_SOURCES)]


def ensure_binary(path: str | None = None, log=None) -> Path:
    """The SITL binary: ``path`` as given, or the default build, built (again) when missing or older
    than its sources. Lifecycle side."""
    if path:
        p = Path(path)
        if not (p.is_file() and os.access(p, os.X_OK)):
            raise SitlError(f"--firmware: '{path}' is not an executable file (build one with: "
                            f"{BUILD_COMMAND}, it is firmware_bridge/firmware/build/tdfh-sitl)")
        return p
    return ensure_built("sitl", DEFAULT_BINARY, _sources(), "the SITL firmware", log=log)


class FirmwareView:
    """What the emulator knows of the firmware's state: its SENSOR flags, its STATUS and the widths
    it drives. A view for the summary, not an implementation of the rules."""

    def __init__(self, wd_ms: int, servo_center_us: int) -> None:
        self.wd_ms = wd_ms
        self.flags = 0
        self.armed = False
        self.rx_ok = self.rx_bad = 0
        self.wd_trips = 0          # watchdog trips seen (rising edges of the SENSOR flag)
        self.out_mr = self.out_tr = codec.ESC_ZERO_US
        self.out_servo = servo_center_us
        self.tick = -1             # the firmware's tick number of the last world datagram


class SitlEmulator(SerialEmulator):
    """``python -m hil serial --mcu sitl``: the daemon's pty at ``link``, the firmware ``binary`` as the
    MCU. The MCU options (watchdog, stuck detector, counts per revolution, clock start) reach the
    firmware through its environment (``board_config``)."""

    mcu_implementation = "sitl"

    def __init__(self, cfg, scenario, link: str, *, binary: Path, **kw) -> None:
        super().__init__(cfg, scenario, link, **kw)
        self.binary = Path(binary)
        self.mcu_implementation = f"sitl ({self.binary.name}: main.c on board/sitl)"
        mk = self._mcu_kw
        self._env = {"TDFH_SITL_WD_MS": str(mk["wd_ms"]), "TDFH_SITL_ENC_STUCK_MS": str(mk["enc_stuck_ms"]),
                     "TDFH_SITL_CPR": str(mk["pitch_cpr"]), "TDFH_SITL_T0_US": str(self.t0_us & 0xFFFFFFFF),
                     "TDFH_SITL_SEQ0": str(kw.get("seq0", 0) & 0xFFFF),
                     # --drift-ppm: the board's tick clock runs at (1 + ppm 1e-6) of the host's
                     "TDFH_SITL_DRIFT_PPB": str(int(round(kw.get("drift_ppm", 0.0) * 1000)))}
        # --transport-delay-ms: the relay holds the host's bytes this long before the firmware gets them
        self._delay_ns = self.delay * PERIOD_NS
        self.delay = 0                     # (the in-process MCU's tick delay; not used here)
        self._held: list[tuple[int, bytes, int | None, int | None, int]] = []  # (due ns, bytes,
        # where the last command and a zero command end in them, when the relay got them)
        self._cmd_relay_ns = 0             # when the relay got the command that ends at _cmd_end
        self._cmd_lat = [0, 0, None]       # commands timed, the sum and the least of their latencies
        self._drift_ppm = kw.get("drift_ppm", 0.0)
        # the firmware's tick rate, measured from its own stamps: per block of RATE_BLOCK ticks the
        # least (stamp - k ms), a tick's deadline plus its smallest lateness; since the last (re)start
        # or skip, which move the deadlines
        self._rate_blocks: list[int] = []
        self._rate_skipped = 0
        self._rate_k0 = 0
        # --protocol-version N: the firmware's HELLO reaches the host as an MCU of version N answers
        self.proto = None if mk["proto"] == codec.PROTOCOL_VERSION else mk["proto"]
        self._stall_left = 0       # SENSOR frames a stall still withholds (one per firmware tick)
        self._fw_tx = 0            # bytes relayed to the firmware since it booted (u32)
        self._cmd_end: int | None = None   # where the last command relayed ends in that stream
        self._cmd_tick: int | None = None  # the firmware tick that received it (from its rx count)
        self._zero_end: int | None = None  # where the first zero command after a fault ends
        self._payload = b""
        m, s = pty.openpty()
        tty.setraw(s)
        tty.setraw(m)
        os.set_blocking(m, False)
        self.fw_master, self.fw_slave = m, s     # the firmware's UART; the slave stays open here
        self.fw_pty = os.ttyname(s)
        self._cls = codec.Decoder({t: self._from_fw for t in (codec.SENSOR, codec.STATUS, codec.HELLO, codec.CALIB_ACK)})
        self._ftype = 0
        self._fw_buf = bytearray()
        self._host_buf = bytearray()
        self._drop_hello = False
        self.proc: subprocess.Popen | None = None
        self.world: socket.socket | None = None
        self.restarts = 0
        self._skipped_before = 0   # ticks the firmware skipped (host away > 100 ms) before a restart
        self.world_bad = 0
        self.fw_rx_overflow = 0
        self.exit_codes: list[int] = []
        try:
            self._spawn()
        except BaseException:
            self.close()
            raise

    def _make_mcu(self, seed: int):
        """Not an MCU: the view of the firmware's state (the firmware runs the rules)."""
        return FirmwareView(self._mcu_kw["wd_ms"], self._mcu_kw["servo_center_us"])

    # ------------------------------------------------------------------ the firmware process
    def _counts(self) -> tuple[int, int]:
        pc, yc = self.plant.sense()
        if self.count0 != (0, 0):
            pc = (pc - self.count0[0] + 0x80000000) % 0x100000000 - 0x80000000
            yc = (yc - self.count0[1] + 0x80000000) % 0x100000000 - 0x80000000
        return pc, yc

    def _send_world(self, kind: int = ANSWER) -> None:
        pc, yc = self._counts()
        try:
            self.world.send(WORLD_IN.pack(pc, yc, 1 if self.estop else 0, 1 if self.enc_line else 0, kind, 0))
        except (BlockingIOError, BrokenPipeError, ConnectionResetError):
            self.world_bad += 1

    def _spawn(self) -> None:
        """Start the firmware (boot): a new world link, the first counts already in it."""
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        ours.setblocking(False)
        self.world = ours
        self._send_world()
        env = {**os.environ, **self._env, "TDFH_SITL_SERIAL": self.fw_pty,
               "TDFH_SITL_WORLD": str(theirs.fileno())}
        try:
            # a session of its own: the operator's Ctrl-C reaches the emulator, which ends the
            # firmware; the firmware also exits when the world link closes (the emulator gone)
            self.proc = subprocess.Popen([str(self.binary)], env=env, pass_fds=(theirs.fileno(),),
                                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         start_new_session=True)
        except OSError as e:
            raise SitlError(f"cannot start the SITL firmware {self.binary}: {e.strerror}") from None
        finally:
            theirs.close()
        if self.nice:
            try:   # the MCU's process gets the emulator's CFS share (never a real-time policy)
                os.setpriority(os.PRIO_PROCESS, self.proc.pid, self.nice)
            except OSError:
                pass
        self.log(f"SITL firmware {self.binary} pid {self.proc.pid} on {self.fw_pty}")

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait(timeout=10)
            self.exit_codes.append(self.proc.returncode)
        if self.world is not None:
            self.world.close()
            self.world = None

    def _inject(self, f: Fault, now: int) -> None:
        f.tick = self.k              # the world's tick: outputs_zero_ticks counts from here
        f.zero_command_ticks = None
        super()._inject(f, now)
        if f.kind == "stall":        # ARG ms of the firmware's clock: its next ARG SENSOR frames
            self.stall_until = 0
            self._stall_left = int(f.arg)
        elif f.kind in BOARD_INPUTS and self.world is not None:
            self._send_world(INPUTS)

    def _end(self, f: Fault, now: int) -> None:
        super()._end(f, now)
        if f.kind in BOARD_INPUTS and self.world is not None:
            self._send_world(INPUTS)

    def _fault_report(self, f: Fault) -> dict:
        """As the in-process MCU's, with ``outputs_zero_ticks``: firmware ticks from the fault to the
        first tick whose ESC widths were both 800 us, and ``zero_command_ticks``: to the tick whose
        receive took the host's first zero command (the MCU's clock, which a loaded host slows)."""
        return {**super()._fault_report(f), "outputs_zero_ticks": getattr(f, "zero_ticks", None),
                "zero_command_ticks": getattr(f, "zero_command_ticks", None)}

    def _reboot(self, f: Fault, now: int) -> None:
        """The MCU reboots: the firmware process is killed and started again on the same pty; what
        it had not sent is lost. The counts go on, or restart at 0 (reset-zero); reset-silent loses
        the boot HELLO on the link."""
        self.wd_trips_before += self.mcu.wd_trips
        self._skipped_before = self.skipped_ticks
        self._kill()
        while _read(self.fw_master):    # what the old firmware wrote and the relay had not read
            pass
        self._fw_buf.clear()
        self._cls.reset()
        try:    # what the old firmware had not read is not the new one's
            termios.tcflush(self.fw_slave, termios.TCIFLUSH)
        except termios.error:
            pass
        self._fw_tx = 0
        self._held.clear()              # bytes in transit to the old firmware are lost with it
        self._rate_blocks = []          # the new firmware's deadlines start afresh
        self._rate_skipped = 0
        self._cmd_end = self._cmd_tick = self._zero_end = None
        self.mcu = FirmwareView(self.mcu.wd_ms, self.mcu.out_servo)
        if f.kind == "reset-zero":
            self.count0 = (self.plant.pc, self.plant.yc)
        self._drop_hello = f.kind == "reset-silent"
        # the rebooted MCU's clock and sequence start from 0
        self._env.update(TDFH_SITL_T0_US="0", TDFH_SITL_SEQ0="0")
        self._wd_seen = 0
        f.notes.update({"counts": "restart" if f.kind == "reset-zero" else "continue",
                        "boot_hello": f.kind != "reset-silent", "max_esc_us_after": codec.ESC_ZERO_US,
                        "armed_after": False})
        self.resets.append(f)
        self.restarts += 1
        self._spawn()

    # ------------------------------------------------------------------ firmware -> host
    def _from_fw(self, p) -> None:
        self._payload = p
        t = self._ftype = p[0]
        m = self.mcu
        if t == codec.SENSOR:
            flags = p[1]
            if flags & codec.F_WATCHDOG and not m.flags & codec.F_WATCHDOG:
                m.wd_trips += 1
                now = time.perf_counter_ns()
                # in the firmware's ticks: the one that sent this frame (from its timestamp) and the
                # one whose receive took the last command (from the firmware's byte count)
                t_us = codec.SENSOR_S.unpack(p)[3]
                k_trip = ((t_us - int(self._env["TDFH_SITL_T0_US"])) & 0xFFFFFFFF) // 1000
                self.watchdog.append({"t_s": round(self.now_s(now), 4),
                                      "since_last_command_ms": round((now - self.last_cmd_ns) / 1e6, 3)
                                      if self.last_cmd_ns else None,
                                      "mcu_ticks_since_last_command": None if self._cmd_tick is None
                                      else k_trip + 1 - self._cmd_tick})
                self.log(f"MCU watchdog tripped at {self.now_s(now):.3f} s")
            m.flags = flags
            m.armed = bool(flags & codec.F_ARMED)
            if m.armed and self.resets:
                self.resets[-1].notes["armed_after"] = True
        elif t == codec.STATUS:
            _, _maj, _min, _state, _wd, m.rx_bad, m.rx_ok = codec.STATUS_S.unpack(p)

    def _relay_from_fw(self, now: int) -> None:
        buf = self._fw_buf
        buf += _read(self.fw_master)
        out = bytearray()
        online = now >= self.disconnected_until
        for frame in _frames(buf):
            self._ftype = 0
            self._cls.feed(frame)
            t = self._ftype
            if t == codec.HELLO and self._drop_hello:
                self._drop_hello = False          # reset-silent: the boot HELLO is lost
                continue
            if t == codec.HELLO and self.proto is not None:
                h = codec.fields(self._payload)
                frame = bytes(codec.frame(codec.hello_payload(self.proto, h["wd_ms"], h["pitch_cpr"], h["yaw_cpr"])))
            garbage = b""
            if t == codec.SENSOR:
                if self.garbage_rate and self.rng.random() < self.garbage_rate * 1e-3:
                    garbage = bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(1, 17)))
                for f in self.faults:
                    if f.kind == "garbage" and f.injected_ns and not f.notes:
                        garbage += bytes(self.rng.randrange(256) for _ in range(int(f.arg)))
                        f.notes["bytes"] = int(f.arg)
            if not online:
                self.frames_offline += t == codec.SENSOR
                continue
            if self._stall_left:
                if t == codec.SENSOR:
                    self.frames_stalled += 1
                    self._stall_left -= 1
                continue
            frame = self._tx_faults(frame)
            if frame is None:
                continue
            self.garbage_bytes += len(garbage)
            out += garbage
            out += frame
            self.frames_sent += 1
        if len(buf) > HOST_BUF_MAX:
            buf.clear()
        if out and self.master >= 0:
            try:
                if os.write(self.master, out) < len(out):
                    self.tx_overflow += 1
            except OSError:
                self.tx_overflow += 1

    # ------------------------------------------------------------------ host -> firmware
    def _relay_from_host(self, now: int) -> None:
        data = _read(self.master)
        if not data:
            return
        if self.bitflip:
            data = self._flip_rx(data)
        buf = self._host_buf
        buf += data
        out = bytearray()
        cmd_end = zero_end = None           # where in ``out`` the last command / a zero command ends
        for frame in _frames(buf):
            if self.drop and self.rng.random() < self.drop:
                self.commands_dropped += 1
                continue
            out += frame
            n = len(self._rx)
            self.dec.feed(frame)
            if len(self._rx) > n and self._rx[-1][0] == codec.COMMAND:
                cmd_end = len(out)
                _, _seq, mr, tr, word = codec.COMMAND_S.unpack(self._rx[-1])
                if (zero_end is None and not word & codec.CMD_ARMED and mr == tr == codec.ESC_ZERO_US
                        and any(f.injected_ns and f.zero_command_ticks is None for f in self.faults)):
                    zero_end = cmd_end
        if len(buf) > HOST_BUF_MAX:     # no delimiter in sight: the firmware's decoder sorts it out
            out += buf
            self.dec.feed(bytes(buf))
            buf.clear()
        if out:
            if self._delay_ns:
                self._held.append((now + self._delay_ns, bytes(out), cmd_end, zero_end, now))
            else:
                self._to_fw(out, cmd_end, zero_end, now)
        for p in self._rx:
            t = p[0]
            if t == codec.COMMAND:
                _, _seq, mr, tr, word = codec.COMMAND_S.unpack(p)
                self._count_command(mr, tr, bool(word & codec.CMD_ARMED), now)
            else:
                self._count_request(t)
        self._rx.clear()

    def _to_fw(self, out, cmd_end: int | None, zero_end: int | None, relay_ns: int) -> None:
        """The host's bytes into the firmware's UART; ``cmd_end``/``zero_end``: where in them the
        last command and the first zero command after a fault end (to find the tick that took them),
        ``relay_ns``: when the relay got them from the host."""
        if cmd_end is not None:
            self._cmd_end = (self._fw_tx + cmd_end) & 0xFFFFFFFF
            self._cmd_relay_ns = relay_ns
        if zero_end is not None and self._zero_end is None:
            self._zero_end = (self._fw_tx + zero_end) & 0xFFFFFFFF
        try:
            n = os.write(self.fw_master, out)
        except OSError:
            n = 0
        self._fw_tx = (self._fw_tx + n) & 0xFFFFFFFF
        if n < len(out):
            self.fw_rx_overflow += 1

    def _release_held(self, now: int) -> None:
        """--transport-delay-ms: the held bytes whose time has come, in order."""
        held = self._held
        while held and held[0][0] <= now:
            _, out, cmd_end, zero_end, relay_ns = held.pop(0)
            self._to_fw(out, cmd_end, zero_end, relay_ns)

    # ------------------------------------------------------------------ the world
    def _world_step(self, now: int) -> bool:
        """Every datagram the firmware sent: one millisecond of the plant each. False when the
        firmware has gone (its end of the link closed)."""
        while True:
            try:
                d = self.world.recv(64)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                return False
            if not d:
                return False
            if len(d) != WORLD_OUT.size:
                self.world_bad += 1
                continue
            k, mr, tr, servo, skipped, fw_ns, rx = WORLD_OUT.unpack(d)
            if self._cmd_end is not None and (rx - self._cmd_end) & 0xFFFFFFFF < 0x80000000:
                self._cmd_tick = k           # this tick's receive took the last command
                self._cmd_end = None
                lat = self._cmd_lat          # from the relay's receipt to the tick that took it
                d = fw_ns - self._cmd_relay_ns
                lat[0] += 1
                lat[1] += d
                if lat[2] is None or d < lat[2]:
                    lat[2] = d
            if self._zero_end is not None and (rx - self._zero_end) & 0xFFFFFFFF < 0x80000000:
                self._zero_end = None        # and the first zero command after a fault
                for f in self.faults:
                    if f.injected_ns and f.zero_command_ticks is None:
                        f.zero_command_ticks = k - f.tick
            self.skipped_ticks = self._skipped_before + skipped
            off = fw_ns - k * PERIOD_NS
            b = k // RATE_BLOCK
            if skipped != self._rate_skipped or (self._rate_blocks and b < self._rate_k0):
                self._rate_skipped = skipped       # a skip or a restart: the deadlines moved
                self._rate_blocks = []
            blocks = self._rate_blocks
            if not blocks:
                self._rate_k0 = b
            i = b - self._rate_k0
            if i == len(blocks):
                blocks.append(off)
            elif 0 <= i < len(blocks) and off < blocks[i]:
                blocks[i] = off
            m = self.mcu
            m.tick, m.out_mr, m.out_tr, m.out_servo = k, mr, tr, servo
            late = now - fw_ns           # the world's delay: the firmware's tick to this step
            if late > PERIOD_NS:
                self.late_ticks += 1
            if late > self.max_late_ns:
                self.max_late_ns = late
            # on the firmware's clock: when it set these widths (outputs_zero_ms is the time from
            # the fault to the tick that drove the zero widths, not to this process seeing them)
            self._track_outputs(mr, tr, servo, codec.CAL_ACTIVE if m.flags & codec.F_CALIB else codec.CAL_OFF,
                                m.armed, fw_ns)
            if mr == codec.ESC_ZERO_US and tr == codec.ESC_ZERO_US:
                for f in self.faults:
                    if f.injected_ns and fw_ns >= f.injected_ns and getattr(f, "zero_ticks", None) is None:
                        f.zero_ticks = self.k - f.tick
            pl = self.plant
            pl.actuate(mr, tr, servo)
            pl.advance()
            if pl.plant.th > self.max_theta:
                self.max_theta = pl.plant.th
            self.k += 1
            self.ticks += 1
            self._send_world()

    def run(self, duration: float | None = None, stop=None, host_gone_s: float | None = None,
            host_wait_s: float | None = None) -> dict:
        """Relay and step the world until ``duration`` s, ``stop()``, ``stop_requested``, the host
        has gone (``host_gone_s``), none came (``host_wait_s``) or the firmware exits by itself."""
        end, gone_ns = self._begin(duration, host_gone_s, host_wait_s)
        now = time.perf_counter_ns
        sel = select.select
        while not self.stop_requested and not (stop is not None and stop()):
            t = now()
            if self._ending(t, end, gone_ns):
                break
            self._faults(t)
            fds = [self.world, self.fw_master] + ([self.master] if self.master >= 0 else [])
            wait = 0.005
            if self._held:          # wake when the oldest held bytes are due
                wait = min(wait, max(0.0, (self._held[0][0] - t) * 1e-9))
            try:
                ready = sel(fds, [], [], wait)[0]
            except InterruptedError:
                continue
            t = now()
            # the host's bytes first: a command relayed before the world's answer reaches the
            # firmware's next tick (it reads its serial after the answer), as a UART would have it
            if self.master >= 0 and self.master in ready:
                self._relay_from_host(t)
            if self._held:
                self._release_held(t)
            if self.fw_master in ready:
                self._relay_from_fw(t)
            if self.world in ready and not self._world_step(t):
                code = self.proc.wait(timeout=10)
                self.exit_codes.append(code)
                self.ended = f"firmware exited ({code})"
                self.log(f"the SITL firmware exited by itself (status {code})")
                self.proc = None
                break
        return self.summary()

    def close(self) -> None:
        self._kill()
        for fd in (self.fw_master, self.fw_slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.fw_master = self.fw_slave = -1
        super().close()

    def tick_rate_ppm(self) -> float | None:
        """How much faster than the host's clock the firmware ticked (ppm), from the lower envelope
        of its stamps over the first and the last complete block since its last start or skip;
        None with fewer than 4 blocks."""
        b = self._rate_blocks[1:-1]          # complete blocks only
        if len(b) < 2:
            return None
        ns_per_tick = PERIOD_NS + (b[-1] - b[0]) / ((len(b) - 1) * RATE_BLOCK)
        return round((PERIOD_NS / ns_per_tick - 1.0) * 1e6, 1)

    def describe(self) -> dict:
        return {**super().describe(),
                "sitl": {"binary": str(self.binary), "firmware_pty": self.fw_pty,
                         "restarts": self.restarts, "exit_codes": self.exit_codes,
                         "world_bad": self.world_bad, "firmware_rx_overflow": self.fw_rx_overflow,
                         "firmware_ticks": self.mcu.tick + 1, "drift_ppm": self._drift_ppm,
                         "tick_rate_ppm": self.tick_rate_ppm(),
                         "transport_delay_ms": self._delay_ns // PERIOD_NS,
                         # from the relay's receipt of a command to the firmware tick that took it
                         "command_latency_ms": {"count": self._cmd_lat[0],
                                                "mean": round(self._cmd_lat[1] / self._cmd_lat[0] / 1e6, 3)
                                                if self._cmd_lat[0] else None,
                                                "min": None if self._cmd_lat[2] is None
                                                else round(self._cmd_lat[2] / 1e6, 3)}}}

