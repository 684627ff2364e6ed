/*
 * The firmware's main loop, the same for every board: the board layer (board/board.h) feeds the
 * portable MCU side (tdfh_mcu.c) and sends what it answers. The Nucleo image and the host SITL
 * binary (board/sitl/) are both built from this file. Build with -DTDFH_USE_CAN=1 for the CAN
 * link, else the serial link.
 */
#include "board/board.h"
#include "tdfh_mcu.h"

#ifndef TDFH_USE_CAN
#define TDFH_USE_CAN 0
#endif

/* firmware configuration: must match the daemon's [encoder] counts_per_rev (checked at HELLO); a
 * board may override it at start (board_config: the SITL board takes it from its environment) */
#define CFG_WD_MS 50u
#define CFG_ENC_STUCK_MS 500u
#define CFG_STATUS_MS 100u
#define CFG_SERVO_CENTER_US 1500u
#define CFG_PITCH_CPR 4096u
#define CFG_YAW_CPR 4096u
#define CFG_SEQ0 0u

static tdfh_mcu_t mcu;

static void send(const tdfh_msg_t *m)
{
#if TDFH_USE_CAN
    uint8_t d[8], meta[8];
    uint32_t id;
    if (m->type == TDFH_SENSOR) {
        tdfh_can_sensor(&m->u.sensor, d, meta);
        (void)board_can_send(TDFH_CAN_COUNTS, d, 8u);
        (void)board_can_send(TDFH_CAN_META, meta, 8u);
    } else {
        size_t n = tdfh_can_pack(m, &id, d);
        if (n)
            (void)board_can_send(id, d, (uint8_t)n);
    }
#else
    uint8_t frame[TDFH_MAX_FRAME];
    size_t n = tdfh_encode(m, frame);
    board_serial_write(frame, n);
#endif
}

static void receive(void)
{
    tdfh_msg_t msg, reply;
#if TDFH_USE_CAN
    uint32_t id;
    uint8_t data[8], dlc;
    while (board_can_recv(&id, data, &dlc)) {
        if (tdfh_can_unpack(id, data, dlc, &msg) != TDFH_OK)
            tdfh_mcu_on_bad_frame(&mcu);
        else if (tdfh_mcu_on_message(&mcu, &msg, &reply))
            send(&reply);
    }
#else
    static tdfh_decoder_t dec;
    static int started;
    uint8_t buf[64];
    size_t n, i;
    if (!started) {
        tdfh_decoder_init(&dec);
        started = 1;
    }
    while ((n = board_serial_read(buf, sizeof buf)) > 0) {
        for (i = 0; i < n; i++) {
            uint32_t bad = dec.bad;
            if (tdfh_decoder_push(&dec, buf[i], &msg) && tdfh_mcu_on_message(&mcu, &msg, &reply))
                send(&reply);
            if (dec.bad != bad)
                tdfh_mcu_on_bad_frame(&mcu);
        }
    }
#endif
}

int main(void)
{
    tdfh_mcu_config_t cfg;
    tdfh_msg_t sensor, status, hello;
    cfg.wd_ms = CFG_WD_MS;
    cfg.enc_stuck_ms = CFG_ENC_STUCK_MS;
    cfg.status_period_ms = CFG_STATUS_MS;
    cfg.servo_center_us = CFG_SERVO_CENTER_US;
    cfg.pitch_cpr = CFG_PITCH_CPR;
    cfg.yaw_cpr = CFG_YAW_CPR;
    cfg.seq0 = CFG_SEQ0;
    board_config(&cfg);
    board_init(CFG_SERVO_CENTER_US);
    tdfh_mcu_init(&mcu, &cfg, board_seed());
    /* one HELLO at boot, so a host that is already listening learns the MCU restarted */
    hello.type = TDFH_HELLO_REQ;
    hello.u.hello_req_proto = TDFH_PROTOCOL_VERSION;
    if (tdfh_mcu_on_message(&mcu, &hello, &status))
        send(&status);
    for (;;) {
        receive();
        if (board_tick_pending()) {
            int32_t pitch, yaw;
            uint32_t t = board_micros();
            board_encoders(&pitch, &yaw);
            tdfh_mcu_tick(&mcu, t, pitch, yaw, board_estop_open(), board_encoder_fault(), &sensor);
            board_set_pulses(mcu.out.mr_us, mcu.out.tr_us, mcu.out.servo_us);
            send(&sensor);
            if (tdfh_mcu_status(&mcu, &status))
                send(&status);
            board_kick_watchdog();
        }
    }
}
