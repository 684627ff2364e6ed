/*
 * The MCU side of the bench: command handling, the command watchdog, the e-stop latch, the
 * ESC-calibration mode, the encoder-stuck detector, and the frames the MCU sends.
 *
 * Portable C99 with no hardware access: the board layer (board/) feeds it bytes, encoder counts,
 * the e-stop input and a 1 ms tick, and writes its outputs to the PWM timers. The rules exist only
 * here; PROTOCOL.md states them. The HIL emulator runs this file as the SITL firmware, or in its
 * own process as the host library `make libmcu` (build/libtdfh_mcu.so) through ctypes: its mirror
 * of these structs, hil/mcu_core.py, is checked against host/tdfh_layout.c at load, so a change
 * here must be followed there.
 *
 * Output rules (SPEC section 6):
 * - The ESC outputs are 800 us (the zero command) unless armed or calibrating. The PWM signal is
 *   never switched off.
 * - No valid command for wd_ms while armed: the watchdog trips, the ESCs get 800 us, the servo is
 *   centred, and the trip latches (F_WATCHDOG) until a disarmed command arrives.
 * - The e-stop input opening does the same at once, and latches (F_ESTOP) until the input is
 *   closed and a disarmed command arrives.
 * - An armed command is refused (F_ARM_REFUSED) while any latch is set or in calibration.
 * - After boot an armed command is refused until a disarmed command has arrived (the arming edge):
 *   a rebooted MCU never re-arms by itself. F_BOOT is set from boot until that disarmed command,
 *   so the host also learns of the reboot from the flags when the boot HELLO is lost.
 * - Calibration is the only state in which the ESCs get more than 800 us while disarmed. It is
 *   entered with CALIB ENTER (magic) then CALIB CONFIRM (the token the MCU returned) within 1 s,
 *   only while disarmed and without e-stop; it has its own watchdog on CALIB PULSE frames and ends
 *   on EXIT, an armed command, the e-stop or the watchdog.
 */
#ifndef TDFH_MCU_H
#define TDFH_MCU_H

#include "tdfh_proto.h"

typedef struct {
    uint16_t wd_ms;            /* command watchdog (1..255) */
    uint16_t enc_stuck_ms;     /* encoder-stuck detector while the rotors are driven; 0 = off */
    uint16_t status_period_ms; /* STATUS every this many ticks */
    uint16_t servo_center_us;
    uint32_t pitch_cpr, yaw_cpr;
    uint16_t seq0;             /* the first SENSOR sequence number (0 on a board; wraps at 2^16) */
} tdfh_mcu_config_t;

typedef struct {
    uint16_t mr_us, tr_us, servo_us;
} tdfh_outputs_t;

typedef struct {
    tdfh_mcu_config_t cfg;
    uint32_t now_ms;
    uint8_t armed, link, have_cmd, wd_latched, estop_latched, estop_input, arm_refused, enc_fault;
    uint8_t boot; /* set at boot, cleared by the first valid disarmed command */
    uint32_t last_cmd_ms;
    tdfh_command_t cmd;
    uint8_t cal_state;
    uint32_t cal_token, cal_deadline_ms, cal_last_ms;
    uint16_t cal_mr_us, cal_tr_us;
    uint8_t wd_trips;
    uint16_t rx_bad, rx_ok;
    uint16_t seq;
    int32_t last_pitch, last_yaw;
    uint32_t pitch_same_ms, yaw_same_ms;
    uint32_t rng;
    tdfh_outputs_t out;
} tdfh_mcu_t;

void tdfh_mcu_init(tdfh_mcu_t *m, const tdfh_mcu_config_t *cfg, uint32_t seed);
/* a frame the decoder refused (counted in STATUS rx_bad) */
void tdfh_mcu_on_bad_frame(tdfh_mcu_t *m);
/* a message from the host; returns 1 when *reply holds an answer to send (HELLO, CALIB_ACK) */
int tdfh_mcu_on_message(tdfh_mcu_t *m, const tdfh_msg_t *msg, tdfh_msg_t *reply);
/* one 1 ms tick: encoder counts (int32, free running), e-stop input (1 = open), an encoder
 * hardware fault from the board; updates m->out and fills *sensor with the frame to send */
void tdfh_mcu_tick(tdfh_mcu_t *m, uint32_t t_us, int32_t pitch, int32_t yaw, int estop_open,
                   int enc_hw_fault, tdfh_msg_t *sensor);
/* 1 when a STATUS is due after this tick; fills *status */
int tdfh_mcu_status(const tdfh_mcu_t *m, tdfh_msg_t *status);

#endif
