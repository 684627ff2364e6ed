/*
 * Host library only (make libmcu, $(BUILD)/libtdfh_mcu.so with tdfh_mcu.c and tdfh_proto.c): the
 * layout of the structs that the Python binding (hil/mcu_core.py) mirrors with ctypes. The binding
 * compares every field's offset and size, and each struct's size, with these tables when it loads
 * the library, so that a change of tdfh_mcu.h or tdfh_proto.h stops it with a message instead of
 * corrupting memory. Not built into any firmware image.
 */
#include <stddef.h>
#include <string.h>

#include "../tdfh_mcu.h"

typedef struct {
    const char *name; /* dotted path of the member, as in C: "cfg.wd_ms", "u.sensor.flags" */
    size_t offset, size;
} tdfh_field_t;

/* sizeof the named struct ("tdfh_mcu_t", "tdfh_msg_t"); 0 when the name is unknown */
size_t tdfh_layout_sizeof(const char *type);
/* the fields of the named struct into *fields; returns their number, 0 when the name is unknown */
size_t tdfh_layout_fields(const char *type, const tdfh_field_t **fields);

#define F(T, f) {#f, offsetof(T, f), sizeof(((T *)0)->f)}
#define N(a) (sizeof(a) / sizeof((a)[0]))

static const tdfh_field_t mcu_fields[] = {
    F(tdfh_mcu_t, cfg.wd_ms), F(tdfh_mcu_t, cfg.enc_stuck_ms), F(tdfh_mcu_t, cfg.status_period_ms),
    F(tdfh_mcu_t, cfg.servo_center_us), F(tdfh_mcu_t, cfg.pitch_cpr), F(tdfh_mcu_t, cfg.yaw_cpr),
    F(tdfh_mcu_t, cfg.seq0), F(tdfh_mcu_t, now_ms), F(tdfh_mcu_t, armed), F(tdfh_mcu_t, link),
    F(tdfh_mcu_t, have_cmd), F(tdfh_mcu_t, wd_latched), F(tdfh_mcu_t, estop_latched),
    F(tdfh_mcu_t, estop_input), F(tdfh_mcu_t, arm_refused), F(tdfh_mcu_t, enc_fault),
    F(tdfh_mcu_t, boot), F(tdfh_mcu_t, last_cmd_ms), F(tdfh_mcu_t, cmd.seq), F(tdfh_mcu_t, cmd.mr_us),
    F(tdfh_mcu_t, cmd.tr_us), F(tdfh_mcu_t, cmd.servo_us), F(tdfh_mcu_t, cmd.armed),
    F(tdfh_mcu_t, cmd.reserved), F(tdfh_mcu_t, cal_state), F(tdfh_mcu_t, cal_token),
    F(tdfh_mcu_t, cal_deadline_ms), F(tdfh_mcu_t, cal_last_ms), F(tdfh_mcu_t, cal_mr_us),
    F(tdfh_mcu_t, cal_tr_us), F(tdfh_mcu_t, wd_trips), F(tdfh_mcu_t, rx_bad), F(tdfh_mcu_t, rx_ok),
    F(tdfh_mcu_t, seq), F(tdfh_mcu_t, last_pitch), F(tdfh_mcu_t, last_yaw), F(tdfh_mcu_t, pitch_same_ms),
    F(tdfh_mcu_t, yaw_same_ms), F(tdfh_mcu_t, rng), F(tdfh_mcu_t, out.mr_us), F(tdfh_mcu_t, out.tr_us),
    F(tdfh_mcu_t, out.servo_us),
};

static const tdfh_field_t msg_fields[] = {
    F(tdfh_msg_t, type), F(tdfh_msg_t, u.sensor.flags), F(tdfh_msg_t, u.sensor.seq),
    F(tdfh_msg_t, u.sensor.t_us), F(tdfh_msg_t, u.sensor.pitch), F(tdfh_msg_t, u.sensor.yaw),
    F(tdfh_msg_t, u.command.seq), F(tdfh_msg_t, u.command.mr_us), F(tdfh_msg_t, u.command.tr_us),
    F(tdfh_msg_t, u.command.servo_us), F(tdfh_msg_t, u.command.armed), F(tdfh_msg_t, u.command.reserved),
    F(tdfh_msg_t, u.status.fw_major), F(tdfh_msg_t, u.status.fw_minor), F(tdfh_msg_t, u.status.state),
    F(tdfh_msg_t, u.status.wd_trips), F(tdfh_msg_t, u.status.rx_bad), F(tdfh_msg_t, u.status.rx_ok),
    F(tdfh_msg_t, u.hello.proto), F(tdfh_msg_t, u.hello.wd_ms), F(tdfh_msg_t, u.hello.pitch_cpr),
    F(tdfh_msg_t, u.hello.yaw_cpr), F(tdfh_msg_t, u.hello_req_proto), F(tdfh_msg_t, u.calib.op),
    F(tdfh_msg_t, u.calib.arg), F(tdfh_msg_t, u.calib_ack.op), F(tdfh_msg_t, u.calib_ack.result),
    F(tdfh_msg_t, u.calib_ack.state), F(tdfh_msg_t, u.calib_ack.token),
};

static const tdfh_field_t config_fields[] = {
    F(tdfh_mcu_config_t, wd_ms), F(tdfh_mcu_config_t, enc_stuck_ms),
    F(tdfh_mcu_config_t, status_period_ms), F(tdfh_mcu_config_t, servo_center_us),
    F(tdfh_mcu_config_t, pitch_cpr), F(tdfh_mcu_config_t, yaw_cpr), F(tdfh_mcu_config_t, seq0),
};

static const struct {
    const char *name;
    size_t size;
    const tdfh_field_t *fields;
    size_t n;
} types[] = {
    {"tdfh_mcu_t", sizeof(tdfh_mcu_t), mcu_fields, N(mcu_fields)},
    {"tdfh_msg_t", sizeof(tdfh_msg_t), msg_fields, N(msg_fields)},
    {"tdfh_mcu_config_t", sizeof(tdfh_mcu_config_t), config_fields, N(config_fields)},
};

size_t tdfh_layout_sizeof(const char *type)
{
    size_t i;
    for (i = 0; i < N(types); i++)
        if (strcmp(types[i].name, type) == 0)
            return types[i].size;
    return 0;
}

size_t tdfh_layout_fields(const char *type, const tdfh_field_t **fields)
{
    size_t i;
    for (i = 0; i < N(types); i++)
        if (strcmp(types[i].name, type) == 0) {
            *fields = types[i].fields;
            return types[i].n;
        }
    *fields = NULL;
    return 0;
}
