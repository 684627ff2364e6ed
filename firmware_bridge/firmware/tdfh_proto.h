/*
 * tdfh wire protocol v1: message layouts, COBS framing, CRC-32C, the CAN split.
 *
 * Portable C99, no allocation, no libc (only the compiler's <stdint.h> and <stddef.h>). The same
 * layouts as firmware_bridge/codec.py, checked against the same vectors (firmware_bridge/vectors.txt).
 * The specification is firmware_bridge/PROTOCOL.md.
 */
#ifndef TDFH_PROTO_H
#define TDFH_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define TDFH_PROTOCOL_VERSION 1u
#define TDFH_FW_MAJOR 1u
#define TDFH_FW_MINOR 0u

/* message types (first payload byte) */
enum {
    TDFH_SENSOR = 0x01,
    TDFH_COMMAND = 0x02,
    TDFH_STATUS = 0x03,
    TDFH_HELLO = 0x04,
    TDFH_HELLO_REQ = 0x05,
    TDFH_CALIB = 0x06,
    TDFH_CALIB_ACK = 0x07
};

/* payload lengths, type byte included */
#define TDFH_LEN_SENSOR 16u
#define TDFH_LEN_COMMAND 9u
#define TDFH_LEN_STATUS 9u
#define TDFH_LEN_HELLO 9u
#define TDFH_LEN_HELLO_REQ 2u
#define TDFH_LEN_CALIB 9u
#define TDFH_LEN_CALIB_ACK 9u
#define TDFH_MAX_PAYLOAD 16u
#define TDFH_CRC_LEN 4u
/* longest frame on the wire without / with its 0x00 delimiter */
#define TDFH_MAX_WIRE (TDFH_MAX_PAYLOAD + TDFH_CRC_LEN + 1u)
#define TDFH_MAX_FRAME (TDFH_MAX_WIRE + 1u)

/* SENSOR flags */
#define TDFH_F_ENC_FAULT 0x01u
#define TDFH_F_ESTOP 0x02u
#define TDFH_F_WATCHDOG 0x04u
#define TDFH_F_ARMED 0x08u
#define TDFH_F_CALIB 0x10u
#define TDFH_F_LINK 0x20u
#define TDFH_F_ARM_REFUSED 0x40u
#define TDFH_F_BOOT 0x80u /* no disarmed command since boot: armed commands are refused */

/* COMMAND last word */
#define TDFH_CMD_SERVO_MASK 0x0FFFu
#define TDFH_CMD_ARMED 0x1000u
#define TDFH_CMD_RESERVED 0xE000u

/* STATUS state byte */
#define TDFH_S_WATCHDOG 0x01u
#define TDFH_S_ESTOP_INPUT 0x02u
#define TDFH_S_ESTOP_LATCH 0x04u
#define TDFH_S_ARMED 0x08u
#define TDFH_S_CALIB 0x10u
#define TDFH_S_LINK 0x20u
#define TDFH_S_ENC_FAULT 0x40u

/* pulse limits, us */
#define TDFH_ESC_ZERO_US 800u
#define TDFH_ESC_MAX_US 2000u
#define TDFH_SERVO_MIN_US 500u
#define TDFH_SERVO_MAX_US 2500u

/* calibration */
enum { TDFH_CAL_ENTER = 1, TDFH_CAL_CONFIRM = 2, TDFH_CAL_PULSE = 3, TDFH_CAL_EXIT = 4 };
#define TDFH_CAL_MAGIC 0x424C4143u /* "CALB" little-endian */
enum {
    TDFH_CAL_OK = 0,
    TDFH_CAL_REFUSED_ARMED,
    TDFH_CAL_REFUSED_ESTOP,
    TDFH_CAL_BAD_MAGIC,
    TDFH_CAL_BAD_TOKEN,
    TDFH_CAL_NOT_ACTIVE,
    TDFH_CAL_BAD_PULSE,
    TDFH_CAL_BAD_OP
};
enum { TDFH_CAL_OFF = 0, TDFH_CAL_PENDING = 1, TDFH_CAL_ACTIVE = 2 };
#define TDFH_CAL_CONFIRM_MS 1000u

/* CAN identifiers (11 bit) */
#define TDFH_CAN_CMD 0x100u
#define TDFH_CAN_COUNTS 0x110u
#define TDFH_CAN_META 0x111u
#define TDFH_CAN_STATUS 0x120u
#define TDFH_CAN_HELLO 0x130u
#define TDFH_CAN_HELLO_REQ 0x140u
#define TDFH_CAN_CALIB 0x150u
#define TDFH_CAN_CALIB_ACK 0x151u

/* decoder refusal reasons (negative return values) */
enum { TDFH_OK = 0, TDFH_BAD_COBS = -1, TDFH_BAD_LENGTH = -2, TDFH_BAD_TYPE = -3, TDFH_BAD_CRC = -4 };

typedef struct {
    uint8_t flags;
    uint16_t seq;
    uint32_t t_us;
    int32_t pitch;
    int32_t yaw;
} tdfh_sensor_t;

typedef struct {
    uint16_t seq;
    uint16_t mr_us;
    uint16_t tr_us;
    uint16_t servo_us; /* 0..4095 */
    uint8_t armed;
    uint8_t reserved; /* bits 13-15 of the last word: must be 0 */
} tdfh_command_t;

typedef struct {
    uint8_t fw_major, fw_minor, state, wd_trips;
    uint16_t rx_bad, rx_ok;
} tdfh_status_t;

typedef struct {
    uint8_t proto, wd_ms;
    uint32_t pitch_cpr, yaw_cpr; /* 24 bit */
} tdfh_hello_t;

typedef struct {
    uint8_t op;
    uint32_t arg;
} tdfh_calib_t;

typedef struct {
    uint8_t op, result, state;
    uint32_t token;
} tdfh_calib_ack_t;

typedef struct {
    uint8_t type;
    union {
        tdfh_sensor_t sensor;
        tdfh_command_t command;
        tdfh_status_t status;
        tdfh_hello_t hello;
        uint8_t hello_req_proto;
        tdfh_calib_t calib;
        tdfh_calib_ack_t calib_ack;
    } u;
} tdfh_msg_t;

/* byte loops (the codec uses no libc) */
void tdfh_zero(void *dst, size_t n);
void tdfh_copy(void *dst, const void *src, size_t n);

/* payload length of a type, 0 if unknown */
size_t tdfh_payload_len(uint8_t type);

uint32_t tdfh_crc32c(const uint8_t *data, size_t n);

/* COBS of n < 254 bytes into out (n + 2 bytes: the code bytes and the 0x00 delimiter); returns the
 * bytes written, delimiter included */
size_t tdfh_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* inverse for one frame without its delimiter; returns the decoded length or TDFH_BAD_COBS */
int tdfh_cobs_decode(const uint8_t *in, size_t n, uint8_t *out);

/* message <-> payload (type byte first); pack returns the length, unpack 0 or a TDFH_BAD_* */
size_t tdfh_pack(const tdfh_msg_t *m, uint8_t *payload);
int tdfh_unpack(const uint8_t *payload, size_t n, tdfh_msg_t *m);

/* a complete frame (CRC, COBS, delimiter) into out[TDFH_MAX_FRAME]; returns its length */
size_t tdfh_encode(const tdfh_msg_t *m, uint8_t *out);
/* check one frame (delimiter excluded): 0 and *m filled, or a TDFH_BAD_* reason */
int tdfh_check_frame(const uint8_t *wire, size_t n, tdfh_msg_t *m);

/* streaming decoder: the same resynchronization as codec.Decoder */
typedef struct {
    uint8_t buf[TDFH_MAX_WIRE];
    uint8_t len;
    uint32_t frames, bad, bad_cobs, bad_length, bad_type, bad_crc, discarded, salvaged;
} tdfh_decoder_t;

void tdfh_decoder_init(tdfh_decoder_t *d);
/* one byte in; returns 1 when a message was accepted into *m, else 0 */
int tdfh_decoder_push(tdfh_decoder_t *d, uint8_t byte, tdfh_msg_t *m);

/* CAN: one-to-one messages (data = payload without its type byte). Returns the DLC. */
size_t tdfh_can_pack(const tdfh_msg_t *m, uint32_t *id, uint8_t data[8]);
/* 0 and *m filled, or TDFH_BAD_TYPE (unknown id) / TDFH_BAD_LENGTH (wrong DLC) / a field error */
int tdfh_can_unpack(uint32_t id, const uint8_t *data, size_t dlc, tdfh_msg_t *m);
/* the sample as two frames: counts (0x110) then meta (0x111) */
void tdfh_can_sensor(const tdfh_sensor_t *s, uint8_t counts[8], uint8_t meta[8]);
/* reassemble: 0 and *s filled when meta matches counts (pair check), else TDFH_BAD_CRC */
int tdfh_can_sensor_join(const uint8_t counts[8], const uint8_t meta[8], tdfh_sensor_t *s);

#endif
