/* The MCU side of the bench: see tdfh_mcu.h. */
#include "tdfh_mcu.h"

static uint32_t xorshift(uint32_t *s)
{
    uint32_t x = *s ? *s : 0x9E3779B9u;
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    *s = x;
    return x;
}

void tdfh_mcu_init(tdfh_mcu_t *m, const tdfh_mcu_config_t *cfg, uint32_t seed)
{
    tdfh_zero(m, sizeof(*m));
    m->cfg = *cfg;
    m->rng = seed;
    m->boot = 1;
    m->seq = cfg->seq0;
    m->out.mr_us = TDFH_ESC_ZERO_US;
    m->out.tr_us = TDFH_ESC_ZERO_US;
    m->out.servo_us = cfg->servo_center_us;
}

void tdfh_mcu_on_bad_frame(tdfh_mcu_t *m) { m->rx_bad++; }

static int pulse_ok(uint32_t us) { return us >= TDFH_ESC_ZERO_US && us <= TDFH_ESC_MAX_US; }

static void exit_calibration(tdfh_mcu_t *m) { m->cal_state = TDFH_CAL_OFF; }

static void on_command(tdfh_mcu_t *m, const tdfh_command_t *c)
{
    if (c->reserved || !pulse_ok(c->mr_us) || !pulse_ok(c->tr_us) ||
        c->servo_us < TDFH_SERVO_MIN_US || c->servo_us > TDFH_SERVO_MAX_US) {
        m->rx_bad++; /* out of range: not a valid command, it does not feed the watchdog */
        return;
    }
    m->rx_ok++;
    m->cmd = *c;
    m->have_cmd = 1;
    m->link = 1;
    m->last_cmd_ms = m->now_ms;
    if (!c->armed) {
        m->armed = 0;
        m->wd_latched = 0;
        if (!m->estop_input)
            m->estop_latched = 0;
        m->arm_refused = 0;
        m->enc_fault = 0;
        m->boot = 0;
        return;
    }
    if (m->boot || m->wd_latched || m->estop_latched || m->estop_input || m->cal_state != TDFH_CAL_OFF) {
        if (m->cal_state != TDFH_CAL_OFF)
            exit_calibration(m);
        m->armed = 0;
        m->arm_refused = 1;
        return;
    }
    m->armed = 1;
}

static int on_calib(tdfh_mcu_t *m, const tdfh_calib_t *c, tdfh_msg_t *reply)
{
    uint8_t result = TDFH_CAL_OK;
    switch (c->op) {
    case TDFH_CAL_ENTER:
        if (c->arg != TDFH_CAL_MAGIC)
            result = TDFH_CAL_BAD_MAGIC;
        else if (m->armed)
            result = TDFH_CAL_REFUSED_ARMED;
        else if (m->estop_input || m->estop_latched)
            result = TDFH_CAL_REFUSED_ESTOP;
        else {
            m->cal_token = xorshift(&m->rng);
            m->cal_state = TDFH_CAL_PENDING;
            m->cal_deadline_ms = m->now_ms + TDFH_CAL_CONFIRM_MS;
        }
        break;
    case TDFH_CAL_CONFIRM:
        if (m->cal_state != TDFH_CAL_PENDING)
            result = TDFH_CAL_NOT_ACTIVE;
        else if (c->arg != m->cal_token) {
            result = TDFH_CAL_BAD_TOKEN;
            exit_calibration(m);
        } else if (m->armed)
            result = TDFH_CAL_REFUSED_ARMED;
        else if (m->estop_input || m->estop_latched)
            result = TDFH_CAL_REFUSED_ESTOP;
        else {
            m->cal_state = TDFH_CAL_ACTIVE;
            m->cal_mr_us = TDFH_ESC_ZERO_US;
            m->cal_tr_us = TDFH_ESC_ZERO_US;
            m->cal_last_ms = m->now_ms;
        }
        break;
    case TDFH_CAL_PULSE: {
        uint32_t mr = c->arg & 0xFFFFu, tr = c->arg >> 16;
        if (m->cal_state != TDFH_CAL_ACTIVE)
            result = TDFH_CAL_NOT_ACTIVE;
        else if (!pulse_ok(mr) || !pulse_ok(tr))
            result = TDFH_CAL_BAD_PULSE;
        else {
            m->cal_mr_us = (uint16_t)mr;
            m->cal_tr_us = (uint16_t)tr;
            m->cal_last_ms = m->now_ms;
        }
        break;
    }
    case TDFH_CAL_EXIT:
        exit_calibration(m);
        break;
    default:
        result = TDFH_CAL_BAD_OP;
        break;
    }
    tdfh_zero(reply, sizeof(*reply));
    reply->type = TDFH_CALIB_ACK;
    reply->u.calib_ack.op = c->op;
    reply->u.calib_ack.result = result;
    reply->u.calib_ack.state = m->cal_state;
    reply->u.calib_ack.token = m->cal_state == TDFH_CAL_OFF ? 0u : m->cal_token;
    return 1;
}

int tdfh_mcu_on_message(tdfh_mcu_t *m, const tdfh_msg_t *msg, tdfh_msg_t *reply)
{
    switch (msg->type) {
    case TDFH_COMMAND:
        on_command(m, &msg->u.command);
        return 0;
    case TDFH_HELLO_REQ:
        tdfh_zero(reply, sizeof(*reply));
        reply->type = TDFH_HELLO;
        reply->u.hello.proto = TDFH_PROTOCOL_VERSION;
        reply->u.hello.wd_ms = (uint8_t)m->cfg.wd_ms;
        reply->u.hello.pitch_cpr = m->cfg.pitch_cpr;
        reply->u.hello.yaw_cpr = m->cfg.yaw_cpr;
        return 1;
    case TDFH_CALIB:
        return on_calib(m, &msg->u.calib, reply);
    default:
        m->rx_bad++; /* a valid frame of a type the MCU never receives */
        return 0;
    }
}

static void stuck_check(tdfh_mcu_t *m, int32_t pitch, int32_t yaw)
{
    int driven = m->out.mr_us > TDFH_ESC_ZERO_US || m->out.tr_us > TDFH_ESC_ZERO_US;
    if (!m->cfg.enc_stuck_ms || !driven) {
        m->pitch_same_ms = m->yaw_same_ms = 0;
    } else {
        m->pitch_same_ms = pitch == m->last_pitch ? m->pitch_same_ms + 1u : 0u;
        m->yaw_same_ms = yaw == m->last_yaw ? m->yaw_same_ms + 1u : 0u;
        if (m->pitch_same_ms >= m->cfg.enc_stuck_ms || m->yaw_same_ms >= m->cfg.enc_stuck_ms)
            m->enc_fault = 1;
    }
    m->last_pitch = pitch;
    m->last_yaw = yaw;
}

void tdfh_mcu_tick(tdfh_mcu_t *m, uint32_t t_us, int32_t pitch, int32_t yaw, int estop_open,
                   int enc_hw_fault, tdfh_msg_t *sensor)
{
    uint8_t flags = 0;
    m->now_ms++;
    m->estop_input = (uint8_t)(estop_open ? 1 : 0);
    if (m->estop_input) {
        m->estop_latched = 1;
        m->armed = 0;
        exit_calibration(m);
    }
    if (m->have_cmd && m->now_ms - m->last_cmd_ms > m->cfg.wd_ms) {
        m->link = 0;
        if (m->armed) {
            m->armed = 0;
            m->wd_latched = 1;
            m->wd_trips++;
        }
    }
    if (m->cal_state == TDFH_CAL_PENDING && (int32_t)(m->now_ms - m->cal_deadline_ms) > 0)
        exit_calibration(m);
    if (m->cal_state == TDFH_CAL_ACTIVE && m->now_ms - m->cal_last_ms > m->cfg.wd_ms) {
        exit_calibration(m);
        m->wd_latched = 1;
        m->wd_trips++;
    }
    if (m->cal_state == TDFH_CAL_ACTIVE) {
        m->out.mr_us = m->cal_mr_us;
        m->out.tr_us = m->cal_tr_us;
        m->out.servo_us = m->cfg.servo_center_us;
    } else if (m->armed) {
        m->out.mr_us = m->cmd.mr_us;
        m->out.tr_us = m->cmd.tr_us;
        m->out.servo_us = m->cmd.servo_us;
    } else {
        m->out.mr_us = TDFH_ESC_ZERO_US;
        m->out.tr_us = TDFH_ESC_ZERO_US;
        m->out.servo_us = (m->link && !m->wd_latched && !m->estop_latched) ? m->cmd.servo_us
                                                                            : m->cfg.servo_center_us;
    }

    if (enc_hw_fault)
        m->enc_fault = 1;
    stuck_check(m, pitch, yaw); /* on this tick's outputs: driven rotors shake the encoders */

    if (m->enc_fault)
        flags |= TDFH_F_ENC_FAULT;
    if (m->estop_latched || m->estop_input)
        flags |= TDFH_F_ESTOP;
    if (m->wd_latched)
        flags |= TDFH_F_WATCHDOG;
    if (m->armed)
        flags |= TDFH_F_ARMED;
    if (m->cal_state == TDFH_CAL_ACTIVE)
        flags |= TDFH_F_CALIB;
    if (m->link)
        flags |= TDFH_F_LINK;
    if (m->arm_refused)
        flags |= TDFH_F_ARM_REFUSED;
    if (m->boot)
        flags |= TDFH_F_BOOT;
    tdfh_zero(sensor, sizeof(*sensor));
    sensor->type = TDFH_SENSOR;
    sensor->u.sensor.flags = flags;
    sensor->u.sensor.seq = m->seq++;
    sensor->u.sensor.t_us = t_us;
    sensor->u.sensor.pitch = pitch;
    sensor->u.sensor.yaw = yaw;
}

int tdfh_mcu_status(const tdfh_mcu_t *m, tdfh_msg_t *status)
{
    uint8_t s = 0;
    if (!m->cfg.status_period_ms || m->now_ms % m->cfg.status_period_ms)
        return 0;
    if (m->wd_latched)
        s |= TDFH_S_WATCHDOG;
    if (m->estop_input)
        s |= TDFH_S_ESTOP_INPUT;
    if (m->estop_latched)
        s |= TDFH_S_ESTOP_LATCH;
    if (m->armed)
        s |= TDFH_S_ARMED;
    if (m->cal_state == TDFH_CAL_ACTIVE)
        s |= TDFH_S_CALIB;
    if (m->link)
        s |= TDFH_S_LINK;
    if (m->enc_fault)
        s |= TDFH_S_ENC_FAULT;
    tdfh_zero(status, sizeof(*status));
    status->type = TDFH_STATUS;
    status->u.status.fw_major = TDFH_FW_MAJOR;
    status->u.status.fw_minor = TDFH_FW_MINOR;
    status->u.status.state = s;
    status->u.status.wd_trips = m->wd_trips;
    status->u.status.rx_bad = m->rx_bad;
    status->u.status.rx_ok = m->rx_ok;
    return 1;
}
