/*
 * The thin board layer: everything the portable MCU side (tdfh_mcu.c) needs from the hardware.
 * One implementation per board, in its own folder; nucleo_f446re/ is the reference board, sitl/ the
 * host board (the firmware in the loop of the HIL emulator). main.c runs on every board.
 */
#ifndef TDFH_BOARD_H
#define TDFH_BOARD_H

#include <stddef.h>
#include <stdint.h>

#include "tdfh_mcu.h"

/* the firmware's configuration, before board_init: a board may change the defaults main.c put in
 * (the Nucleo keeps them; the SITL board takes them from its environment) */
void board_config(tdfh_mcu_config_t *cfg);
/* clocks, pins, timers, UART or CAN, watchdog; PWM outputs start at 800/800/centre */
void board_init(uint16_t servo_center_us);
/* set by the 1 kHz tick interrupt; returns 1 once per tick */
int board_tick_pending(void);
/* free-running microseconds, wraps at 2^32 */
uint32_t board_micros(void);
/* the encoder counters, free-running int32 (x4 quadrature) */
void board_encoders(int32_t *pitch, int32_t *yaw);
/* 1 when the e-stop loop is open (normally closed contact to ground, pull-up) */
int board_estop_open(void);
/* 1 when the encoder interface reports a fault (line break, ...); 0 on boards that cannot tell */
int board_encoder_fault(void);
/* the next PWM period takes these widths (preloaded: one whole 20 ms frame each, never off) */
void board_set_pulses(uint16_t mr_us, uint16_t tr_us, uint16_t servo_us);
/* byte link (UART): received bytes (non-blocking) and queued transmission */
size_t board_serial_read(uint8_t *buf, size_t cap);
void board_serial_write(const uint8_t *buf, size_t n);
/* CAN link: non-blocking; return 1 when a frame was received / queued */
int board_can_recv(uint32_t *id, uint8_t data[8], uint8_t *dlc);
int board_can_send(uint32_t id, const uint8_t *data, uint8_t dlc);
/* the hardware watchdog (independent of the protocol's command watchdog) */
void board_kick_watchdog(void);
/* a seed for the calibration token */
uint32_t board_seed(void);

#endif
