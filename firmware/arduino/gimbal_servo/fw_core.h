/*
 * fw_core.h - protocol and servo state core of the gimbal_vbac servo firmware.
 *
 * Portable C99, no AVR or Arduino headers: the same file runs on the ATmega32U4 and in the
 * host tests (../test/host_vectors.c), which replay tests/vectors/protocol_vectors.json and must
 * match the Python simulated target byte for byte. ../PROTOCOL.md is normative; section numbers
 * in comments (§n) refer to it.
 *
 * Units: pulses and offsets in ticks of 0.5 us (Timer1 at 16 MHz / 8), speeds in ticks/s,
 * times in ms.
 *
 * Execution model (PROTOCOL.md §8): the core is a deterministic function of the bytes it is
 * fed and the clock it is given. fw_advance() moves the clock and runs every 20 ms servo
 * period that ended on the way; fw_period() runs exactly one period (the AVR calls it from
 * the Timer1 overflow interrupt); fw_rx() processes received bytes at the current clock.
 * The caller must not run fw_period() concurrently with the other calls (on the AVR the
 * interrupt defers the period to the main loop while the main loop is inside the core).
 */
#ifndef FW_CORE_H
#define FW_CORE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FW_PROTOCOL_VERSION 2u /* v2: two-stage failsafe */
#define FW_VERSION_MAJOR 0u
#define FW_VERSION_MINOR 2u
#define FW_VERSION_PATCH 0u

#define FW_SERVO_COUNT 3u
#define FW_PERIOD_MS 20u /* servo period: Timer1 TOP = 40000 ticks of 0.5 us */

/* §1 sizes: body = type, seq, payload[0..40], crc16; a frame on the wire (46 bytes at most)
 * fits one 64-byte USB endpoint packet */
#define FW_BODY_MIN 4u
#define FW_BODY_MAX 44u
#define FW_PAYLOAD_MAX (FW_BODY_MAX - 4u)
/* COBS adds one byte per started 254-byte block: 44 bytes -> 45, plus the 0x00 delimiter */
#define FW_WIRE_MAX (FW_BODY_MAX + 2u)

/* Message types (§4) */
enum {
    FW_MSG_HELLO = 0x01,
    FW_MSG_SET_TARGETS = 0x02,
    FW_MSG_ENABLE = 0x03,
    FW_MSG_DISABLE = 0x04,
    FW_MSG_HOME = 0x05,
    FW_MSG_SET_CALIBRATION = 0x06,
    FW_MSG_SAVE_CALIBRATION = 0x07,
    FW_MSG_GET_STATUS = 0x08,
    FW_MSG_PING = 0x09,
    FW_MSG_CLEAR_FAILSAFE = 0x0A,
    FW_MSG_SET_FAILSAFE = 0x0B,
    FW_MSG_ACK = 0x80,
    FW_MSG_HELLO_REPLY = 0x81,
    FW_MSG_STATUS = 0x88,
    FW_MSG_PONG = 0x89,
    FW_MSG_NAK = 0x8F
};

/* NAK codes (§4) */
enum {
    FW_NAK_UNKNOWN_TYPE = 1,
    FW_NAK_LENGTH = 2,
    FW_NAK_VALUE = 3,
    FW_NAK_STATE = 4,
    FW_NAK_VERSION = 5,
    FW_NAK_EEPROM = 6
};

/* Failsafe actions (§4 SET_FAILSAFE) */
enum { FW_FS_HOLD = 0, FW_FS_HOME = 1, FW_FS_RELEASE = 2 };

/* STATUS flag bits (§4) */
#define FW_STATUS_ENABLED 0x01u
#define FW_STATUS_FAILSAFE 0x02u
#define FW_STATUS_AT_LIMIT0 0x04u /* bits 2..4: servo 0..2 target clamped */
#define FW_STATUS_CAL_EEPROM 0x20u
#define FW_STATUS_FS_ACTION 0x40u /* release_ms of silence passed: failsafe action applied */
/* HELLO_REPLY flag bits (§4) */
#define FW_HELLO_ENABLED 0x01u
#define FW_HELLO_FAILSAFE 0x02u
#define FW_HELLO_CAL_EEPROM 0x04u

/* Calibration limits (§4 SET_CALIBRATION), ticks */
#define FW_PULSE_LIMIT_MIN 500u  /* 250 us */
#define FW_PULSE_LIMIT_MAX 5200u /* 2600 us */
/* Defaults when the EEPROM record is invalid (§4 SAVE_CALIBRATION) */
#define FW_DEFAULT_MIN 1200u        /* 600 us */
#define FW_DEFAULT_CENTRE 3000u     /* 1500 us */
#define FW_DEFAULT_MAX 4800u        /* 2400 us */
#define FW_DEFAULT_MAX_SPEED 12000u /* ticks/s = 6000 us/s */
#define FW_DEFAULT_HOLD_MS 250u     /* failsafe stage 1: hold position, flag latched */
#define FW_DEFAULT_RELEASE_MS 3000u /* failsafe stage 2: the configured action */
#define FW_RATE_CAP_MS 60u /* SET_TARGETS rates extrapolate for at most 60 ms (§4) */
#define FW_TIMEOUT_MIN_MS 20u
#define FW_TIMEOUT_MAX_MS 60000u

/* EEPROM record: magic u16 'GV', version u8, 3 x 9 bytes calibration, hold_ms u16,
 * release_ms u16, action u8, crc u16 (all little-endian); 37 bytes */
#define FW_EEPROM_MAGIC 0x4756u
#define FW_EEPROM_VERSION 2u
#define FW_EEPROM_ADDR 0u
#define FW_EEPROM_RECORD_LEN (3u + 9u * FW_SERVO_COUNT + 5u + 2u)

typedef struct {
    uint16_t min_pulse;    /* ticks */
    uint16_t max_pulse;    /* ticks */
    uint16_t centre_pulse; /* ticks */
    int8_t direction;      /* +1 or -1 */
    uint16_t max_speed;    /* ticks/s */
} fw_cal_t;

/*
 * Hardware interface. Any pointer may be NULL (then the call is skipped; eeprom_read NULL
 * reads as erased). Called from the context of the core call that causes it, so on the AVR
 * `pulses` and `outputs` may run inside the Timer1 overflow interrupt: keep them short.
 */
typedef struct {
    void *ctx;
    /* Read n bytes at addr; returns 0 on success. */
    int (*eeprom_read)(void *ctx, uint16_t addr, uint8_t *buf, uint16_t n);
    /* Write n bytes at addr; returns 0 on success (the core reads back to verify). */
    int (*eeprom_write)(void *ctx, uint16_t addr, const uint8_t *buf, uint16_t n);
    /* Attach (1) or release (0) the servo pulses. */
    void (*outputs)(void *ctx, int enabled);
    /* New commanded pulses, ticks; called after every period update and at init. */
    void (*pulses)(void *ctx, const uint16_t pulse[FW_SERVO_COUNT]);
    /* One complete frame (COBS-encoded, ending in 0x00). The HAL may drop it, never block. */
    void (*tx)(void *ctx, const uint8_t *wire, uint16_t n);
} fw_hal_t;

typedef struct {
    const fw_hal_t *hal;

    /* clock (§8) */
    uint32_t now_ms;         /* current clock, ms since reset */
    uint32_t next_period_ms; /* end of the next servo period not yet run */

    /* receiver */
    uint8_t rx[FW_WIRE_MAX]; /* COBS bytes of the frame being received */
    uint8_t rx_len;
    uint8_t rx_discard; /* frame too long (counted): discard up to the next 0x00 */

    /* configuration (persisted by SAVE_CALIBRATION) */
    fw_cal_t cal[FW_SERVO_COUNT];
    uint16_t fs_hold_ms;    /* silence before the failsafe latches and holds (stage 1) */
    uint16_t fs_release_ms; /* silence before fs_action applies (stage 2), >= fs_hold_ms */
    uint8_t fs_action;
    uint8_t cal_from_eeprom; /* calibration in force was loaded from a valid EEPROM record */

    /* state */
    uint8_t enabled;
    uint8_t failsafe;      /* latched until CLEAR_FAILSAFE */
    uint8_t fs_acted;      /* stage 2 reached: active_action applies until CLEAR_FAILSAFE */
    uint8_t active_action; /* the failsafe action in force when stage 2 triggered */
    uint8_t version_ok;
    uint8_t seq_valid; /* 0: the next host frame is taken as in order (§2) */
    uint8_t last_seq;
    uint8_t at_limit; /* bit i: servo i target was clamped */
    uint16_t pulse[FW_SERVO_COUNT];  /* commanded, ticks */
    uint16_t target[FW_SERVO_COUNT]; /* ticks, always within [min, max] */
    uint16_t max_step;               /* ticks per period from the last SET_TARGETS, 0 = none */
    /* the last accepted SET_TARGETS while it defines the targets (§8): offsets and rates
     * before direction (ticks, ticks/s) and its arrival time (ms) for the extrapolation */
    uint8_t has_setpoint;
    int16_t sp_offset[FW_SERVO_COUNT];
    int16_t sp_rate[FW_SERVO_COUNT];
    uint32_t sp_t_rx_ms;
    uint32_t last_host_ms;           /* time of the last valid host frame */

    /* counters, saturating at 0xFFFF (§4) */
    uint16_t crc_errors;
    uint16_t framing_errors;
    uint16_t dropped;
    uint16_t out_of_order;
} fw_core_t;

/* Reset: clock 0, disabled, calibration from EEPROM (or defaults), pulses at centre. */
void fw_init(fw_core_t *c, const fw_hal_t *hal);
/* Advance the clock to now_ms (never backwards), running each period ending on the way. */
void fw_advance(fw_core_t *c, uint32_t now_ms);
/* Run the next servo period: clock to its end, failsafe check, pulse update. */
void fw_period(fw_core_t *c);
/* Feed received bytes; frames are handled at the current clock, replies go to hal->tx. */
void fw_rx(fw_core_t *c, const uint8_t *data, size_t n);

/* Building blocks, exported for the tests. */
uint16_t fw_crc16(const uint8_t *data, size_t n, uint16_t crc); /* start with 0xFFFF */
/* COBS encode n bytes into out (room for n + n/254 + 1), no delimiter; returns length. */
size_t fw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* COBS decode (no delimiter) into out (room for n); returns length or -1 if malformed. */
int fw_cobs_decode(const uint8_t *in, size_t n, uint8_t *out);

#ifdef __cplusplus
}
#endif

#endif /* FW_CORE_H */
