/* The MCU side against firmware_bridge/mcu_scenarios.txt (tests/test_protocol.py runs the same
 * file through the emulator's ctypes binding of this core, hil/mcu_core.py). Also checks, on every tick of every scenario, that the ESC outputs never leave
 * 800..2000 us and the servo never leaves 500..2500 us: the PWM signal is never switched off.
 * usage: test_mcu PATH/mcu_scenarios.txt */
#define _POSIX_C_SOURCE 200809L
#include "testutil.h"
#include "../tdfh_mcu.h"

typedef struct {
    tdfh_mcu_t mcu;
    tdfh_msg_t sensor, reply, last_ack, last_hello;
    tdfh_command_t last_cmd;
    int reply_type; /* 0 none */
    int status_due;
    uint16_t seq;
    char name[128];
} run_t;

static void start(run_t *r, const tokens_t *t)
{
    tdfh_mcu_config_t cfg;
    const char *name = t->n ? t->key[0] : "?";
    cfg.wd_ms = (uint16_t)get_int(t, "wd_ms", 50);
    cfg.enc_stuck_ms = (uint16_t)get_int(t, "enc_stuck_ms", 0);
    cfg.status_period_ms = (uint16_t)get_int(t, "status_period_ms", 100);
    cfg.servo_center_us = (uint16_t)get_int(t, "servo_center_us", 1500);
    cfg.pitch_cpr = (uint32_t)get_int(t, "pitch_cpr", 4096);
    cfg.yaw_cpr = (uint32_t)get_int(t, "yaw_cpr", 4096);
    cfg.seq0 = (uint16_t)get_int(t, "seq0", 0);
    memset(r, 0, sizeof(*r));
    tdfh_mcu_init(&r->mcu, &cfg, 12345u);
    strncpy(r->name, name, sizeof r->name - 1);
}

static void message(run_t *r, const tdfh_msg_t *m)
{
    tdfh_msg_t reply;
    if (tdfh_mcu_on_message(&r->mcu, m, &reply)) {
        r->reply_type = reply.type;
        if (reply.type == TDFH_CALIB_ACK)
            r->last_ack = reply;
        if (reply.type == TDFH_HELLO)
            r->last_hello = reply;
    } else {
        r->reply_type = 0;
    }
}

static void step(run_t *r, const char *kind, const tokens_t *t)
{
    tdfh_msg_t m;
    memset(&m, 0, sizeof m);
    if (strcmp(kind, "cmd") == 0) {
        m.type = TDFH_COMMAND;
        m.u.command.seq = r->seq++;
        m.u.command.armed = (uint8_t)get_int(t, "armed", 0);
        m.u.command.mr_us = (uint16_t)get_int(t, "mr", 800);
        m.u.command.tr_us = (uint16_t)get_int(t, "tr", 800);
        m.u.command.servo_us = (uint16_t)get_int(t, "servo", 1500);
        m.u.command.reserved = (uint8_t)get_int(t, "reserved", 0);
        r->last_cmd = m.u.command;
        message(r, &m);
    } else if (strcmp(kind, "cal") == 0) {
        const char *arg = get(t, "arg");
        m.type = TDFH_CALIB;
        m.u.calib.op = (uint8_t)get_int(t, "op", 0);
        if (arg && strcmp(arg, "token") == 0)
            m.u.calib.arg = r->last_ack.u.calib_ack.token;
        else
            m.u.calib.arg = (uint32_t)get_int(t, "arg", 0);
        message(r, &m);
    } else if (strcmp(kind, "hello_req") == 0) {
        m.type = TDFH_HELLO_REQ;
        m.u.hello_req_proto = TDFH_PROTOCOL_VERSION;
        message(r, &m);
    } else if (strcmp(kind, "bad") == 0) {
        tdfh_mcu_on_bad_frame(&r->mcu);
    } else if (strcmp(kind, "tick") == 0) {
        long long n = get_int(t, "n", 1), i;
        for (i = 0; i < n; i++) {
            tdfh_msg_t st;
            if (get_int(t, "feed", 0)) {
                tdfh_msg_t c;
                memset(&c, 0, sizeof c);
                c.type = TDFH_COMMAND;
                c.u.command = r->last_cmd;
                c.u.command.seq = r->seq++;
                message(r, &c);
            }
            tdfh_mcu_tick(&r->mcu, (uint32_t)(r->mcu.now_ms * 1000u), (int32_t)get_int(t, "pitch", 0),
                          (int32_t)get_int(t, "yaw", 0), (int)get_int(t, "estop", 0),
                          (int)get_int(t, "hwfault", 0), &r->sensor);
            r->status_due = tdfh_mcu_status(&r->mcu, &st);
            CHECK(r->mcu.out.mr_us >= 800 && r->mcu.out.mr_us <= 2000 && r->mcu.out.tr_us >= 800 &&
                      r->mcu.out.tr_us <= 2000 && r->mcu.out.servo_us >= 500 &&
                      r->mcu.out.servo_us <= 2500,
                  "%s: outputs out of range", r->name);
        }
    } else if (strcmp(kind, "expect") == 0) {
        int i;
        for (i = 0; i < t->n; i++) {
            const char *k = t->key[i];
            const char *v = t->val[i];
            long long want = strtoll(v, NULL, 0), got = -1;
            if (strcmp(k, "reply") == 0) {
                const char *rn = r->reply_type == TDFH_HELLO       ? "HELLO"
                                 : r->reply_type == TDFH_CALIB_ACK ? "CALIB_ACK"
                                                                   : "none";
                CHECK(strcmp(rn, v) == 0, "%s: reply %s, want %s", r->name, rn, v);
                continue;
            }
            if (strcmp(k, "mr") == 0) got = r->mcu.out.mr_us;
            else if (strcmp(k, "tr") == 0) got = r->mcu.out.tr_us;
            else if (strcmp(k, "servo") == 0) got = r->mcu.out.servo_us;
            else if (strcmp(k, "flags") == 0) got = r->sensor.u.sensor.flags;
            else if (strcmp(k, "seq") == 0) got = r->mcu.seq;
            else if (strcmp(k, "wd_trips") == 0) got = r->mcu.wd_trips;
            else if (strcmp(k, "rx_ok") == 0) got = r->mcu.rx_ok;
            else if (strcmp(k, "rx_bad") == 0) got = r->mcu.rx_bad;
            else if (strcmp(k, "cal_state") == 0) got = r->mcu.cal_state;
            else if (strcmp(k, "result") == 0) got = r->last_ack.u.calib_ack.result;
            else if (strcmp(k, "token_nonzero") == 0) got = r->last_ack.u.calib_ack.token != 0;
            else if (strcmp(k, "proto") == 0) got = r->last_hello.u.hello.proto;
            else if (strcmp(k, "wd_ms") == 0) got = r->last_hello.u.hello.wd_ms;
            else if (strcmp(k, "pitch_cpr") == 0) got = r->last_hello.u.hello.pitch_cpr;
            else if (strcmp(k, "status") == 0) got = r->status_due;
            else {
                CHECK(0, "%s: unknown expectation '%s'", r->name, k);
                continue;
            }
            CHECK(got == want, "%s: %s = %lld, want %lld", r->name, k, got, want);
        }
    } else {
        CHECK(0, "%s: unknown step '%s'", r->name, kind);
    }
}

int main(int argc, char **argv)
{
    char line[1024];
    FILE *f;
    run_t r;
    int in = 0, scenarios = 0;
    if (argc < 2) {
        fprintf(stderr, "usage: %s mcu_scenarios.txt\n", argv[0]);
        return 2;
    }
    f = fopen(argv[1], "r");
    if (!f) {
        perror(argv[1]);
        return 2;
    }
    while (fgets(line, sizeof line, f)) {
        tokens_t t;
        char *kind = split_line(line, &t);
        if (!kind)
            continue;
        if (strcmp(kind, "scenario") == 0) {
            start(&r, &t);
            in = 1;
            scenarios++;
        } else if (strcmp(kind, "end") == 0) {
            in = 0;
        } else if (in) {
            step(&r, kind, &t);
        }
    }
    fclose(f);
    CHECK(scenarios >= 20, "only %d scenarios", scenarios);
    return summary("mcu scenarios");
}
