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
 * fed and the clock it is given. fw_advance() moves the clock and runs every period update
 * that falls due on the way (the pulse of the period starting at S is computed at S - 1 ms);
 * fw_period() runs exactly one (the AVR calls it from a Timer3 compare interrupt 1 ms before
 * Timer1's BOTTOM, and moves the clock with fw_tick()); fw_rx() processes received bytes at
 * the current clock. The caller must not run fw_period() concurrently with the other calls
 * (on the AVR the interrupt defers the period to the main loop while the main loop is inside
 * the core, and counts deferred periods).
 */
#ifndef FW_CORE_H
#define FW_CORE_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* v3: caps, boot identity, frame period, A/B EEPROM, clock echo; PRESET_PULSES (0x0D) came
 * with firmware 0.4.0 inside version 3: a 0.3.0 firmware answers it NAK 1, nothing else
 * changed meaning, so hosts and firmwares of either release still understand each other */
#define FW_PROTOCOL_VERSION 3u
#define FW_VERSION_MAJOR 0u
#define FW_VERSION_MINOR 4u
#define FW_VERSION_PATCH 0u

#define FW_SERVO_COUNT 3u

/* ---- mechanical caps: compile-time limits no host can override (PROTOCOL.md §4) -----------
 * SET_CALIBRATION outside them gets NAK 7; an EEPROM record outside them is not loaded. Set
 * them for the servos and the mechanics of your gimbal (edit here, or -D on the compiler
 * command line, e.g. `make CAPS='-DGIMBAL_MAX_PULSE_US=2400'`). */
#ifndef GIMBAL_MIN_PULSE_US
#define GIMBAL_MIN_PULSE_US 500u /* shortest pulse ever output, us */
#endif
#ifndef GIMBAL_MAX_PULSE_US
#define GIMBAL_MAX_PULSE_US 2500u /* longest pulse ever output, us */
#endif
/* Fastest slew of a pulse, us of pulse per second: the speed limit in the servo's own unit
 * (= deg/s x us/deg; 8000 us/s is 800 deg/s at 10 us/deg). max_speed of SET_CALIBRATION
 * cannot exceed it, and cannot be 0: the slew limit can never be switched off. */
#ifndef GIMBAL_MAX_SPEED_US_S
#define GIMBAL_MAX_SPEED_US_S 8000u
#endif
#define FW_CAP_MIN_PULSE (2u * GIMBAL_MIN_PULSE_US)   /* ticks */
#define FW_CAP_MAX_PULSE (2u * GIMBAL_MAX_PULSE_US)   /* ticks */
#define FW_CAP_MAX_SPEED (2u * GIMBAL_MAX_SPEED_US_S) /* ticks/s */

/* ---- servo frame period (PROTOCOL.md §5) --------------------------------------------------
 * Timer1 TOP = period * 2000 - 1 ticks of 0.5 us. Whole milliseconds keep the core's clock an
 * integer millisecond clock (§8): 20 ms = 50 Hz (analog servos) ... 3 ms = 333 Hz (digital).
 * The longest pulse must leave the outputs low for a while in every period (outputs are
 * switched on/off only then, and a digital servo needs a gap). */
#define FW_PERIOD_DEFAULT_MS 20u
#define FW_PERIOD_MAX_MS 20u
#define FW_PERIOD_MIN_MS ((GIMBAL_MAX_PULSE_US + 300u + 999u) / 1000u) /* 3 ms with 2500 us */
/* The pulse that starts at a period start is computed FW_LEAD_MS before it (the AVR runs the
 * period update from a Timer3 compare match 1 ms before Timer1's BOTTOM, where the OCR1x
 * double buffers load): a setpoint received up to then shapes the very next pulse. */
#define FW_LEAD_MS 1u

#if GIMBAL_MIN_PULSE_US < 250u || GIMBAL_MAX_PULSE_US > 2700u || \
    GIMBAL_MIN_PULSE_US >= GIMBAL_MAX_PULSE_US
#error "GIMBAL_MIN_PULSE_US / GIMBAL_MAX_PULSE_US: expected 250 <= min < max <= 2700"
#endif
#if GIMBAL_MAX_SPEED_US_S < 1u || GIMBAL_MAX_SPEED_US_S > 32767u
#error "GIMBAL_MAX_SPEED_US_S: expected 1..32767 us/s"
#endif

/* §1 sizes: body = type, seq, payload[0..48], crc16; a frame on the wire (54 bytes at most)
 * stays below one 64-byte USB endpoint bank */
#define FW_BODY_MIN 4u
#define FW_BODY_MAX 52u
#define FW_PAYLOAD_MAX (FW_BODY_MAX - 4u)
/* COBS adds one byte per started 254-byte block: 52 bytes -> 53, plus the 0x00 delimiter */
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
    FW_MSG_SET_FRAME_PERIOD = 0x0C,
    FW_MSG_PRESET_PULSES = 0x0D, /* while disabled: pulses and targets := where the servos are */
    FW_MSG_HOST_MAX = FW_MSG_PRESET_PULSES, /* the highest host -> firmware type */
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
    FW_NAK_EEPROM = 6,
    FW_NAK_CAP = 7 /* SET_CALIBRATION outside the compile-time mechanical caps */
};

/* Failsafe actions (§4 SET_FAILSAFE) */
enum { FW_FS_HOLD = 0, FW_FS_HOME = 1, FW_FS_RELEASE = 2 };

/* Reset causes (§4 HELLO_REPLY; fw_boot_t) */
enum {
    FW_RESET_UNKNOWN = 0,
    FW_RESET_POWER_ON = 1,   /* PORF, or RAM lost (the .noinit marker invalid) */
    FW_RESET_EXTERNAL = 2,   /* EXTRF: the reset pin */
    FW_RESET_BROWN_OUT = 3,  /* BORF */
    FW_RESET_WATCHDOG = 4,   /* WDRF, or the watchdog interrupt's marker: the main loop hung */
    FW_RESET_BOOTLOADER = 5, /* the Caterina bootloader ran (reset button, brown-out) and
                                cleared MCUSR */
    FW_RESET_UPLOAD = 6      /* a deliberate reset into the bootloader (1200-baud touch) */
};

/* STATUS flag bits (§4) */
#define FW_STATUS_ENABLED 0x01u
#define FW_STATUS_FAILSAFE 0x02u
#define FW_STATUS_AT_LIMIT0 0x04u /* bits 2..4: servo 0..2 target clamped */
#define FW_STATUS_CAL_EEPROM 0x20u
#define FW_STATUS_FS_ACTION 0x40u /* release_ms of silence passed: failsafe action applied */
#define FW_STATUS_SAVING 0x80u    /* an EEPROM save is in progress */
/* HELLO_REPLY flag bits (§4) */
#define FW_HELLO_ENABLED 0x01u
#define FW_HELLO_FAILSAFE 0x02u
#define FW_HELLO_CAL_EEPROM 0x04u

/* Defaults when no EEPROM record is valid (§4 SAVE_CALIBRATION) */
#define FW_DEFAULT_MIN 1200u        /* 600 us */
#define FW_DEFAULT_CENTRE 3000u     /* 1500 us */
#define FW_DEFAULT_MAX 4800u        /* 2400 us */
#define FW_DEFAULT_MAX_SPEED 12000u /* ticks/s = 6000 us/s */
#define FW_DEFAULT_HOLD_MS 250u     /* failsafe stage 1: hold position, flag latched */
#define FW_DEFAULT_RELEASE_MS 3000u /* failsafe stage 2: the configured action */
#define FW_RATE_CAP_MS 60u /* SET_TARGETS rates extrapolate for at most 60 ms (§4) */
#define FW_TIMEOUT_MIN_MS 20u
#define FW_TIMEOUT_MAX_MS 60000u
#if FW_DEFAULT_MIN < FW_CAP_MIN_PULSE || FW_DEFAULT_MAX > FW_CAP_MAX_PULSE || \
    FW_DEFAULT_MAX_SPEED > FW_CAP_MAX_SPEED
#error "the default calibration must lie inside the mechanical caps"
#endif

/* EEPROM (§4 SAVE_CALIBRATION): two record slots, A and B, written alternately; the valid
 * one with the newer sequence number is loaded. A record: magic u16 'GV', version u8 = 3,
 * seq u16, 3 x 9 bytes calibration, hold_ms u16, release_ms u16, action u8, period_ms u8,
 * crc u16 (all little-endian); 40 bytes. One byte at FW_EEPROM_BOOT_ADDR counts cold boots
 * (the high byte of the boot id). */
#define FW_EEPROM_MAGIC 0x4756u
#define FW_EEPROM_VERSION 3u
#define FW_EEPROM_SLOT_A 0u
#define FW_EEPROM_SLOT_B 64u
#define FW_EEPROM_BOOT_ADDR 128u
#define FW_EEPROM_RECORD_LEN (5u + 9u * FW_SERVO_COUNT + 6u + 2u)

typedef struct {
    uint16_t min_pulse;    /* ticks */
    uint16_t max_pulse;    /* ticks */
    uint16_t centre_pulse; /* ticks */
    int8_t direction;      /* +1 or -1 */
    uint16_t max_speed;    /* ticks/s */
} fw_cal_t;

/* What the AVR glue knows about the reset that started this run (fw_init). */
typedef struct {
    uint8_t cause;        /* FW_RESET_* */
    uint8_t warm;         /* 1: RAM survived the reset and prev_boot_id is valid */
    uint16_t prev_boot_id;
} fw_boot_t;

/*
 * Hardware interface. Any pointer may be NULL (then the call is skipped; eeprom_read NULL
 * reads as erased). Called from the context of the core call that causes it, so on the AVR
 * `pulses` and `outputs` may run inside the period interrupt: keep them short.
 */
typedef struct {
    void *ctx;
    /* Read n bytes at addr; returns 0 on success. */
    int (*eeprom_read)(void *ctx, uint16_t addr, uint8_t *buf, uint16_t n);
    /* Write n bytes at addr. Returns 0 when written (the core reads back to verify), 1 when
     * the write has started and goes on in the background (the HAL calls fw_eeprom_done()
     * when it is over; `buf` may be reused at once), or -1 on failure. */
    int (*eeprom_write)(void *ctx, uint16_t addr, const uint8_t *buf, uint16_t n);
    /* Attach (1) or release (0) the servo pulses. */
    void (*outputs)(void *ctx, int enabled);
    /* New commanded pulses (ticks) for the period that starts next, lasting period_ms;
     * called after every period update and at init. */
    void (*pulses)(void *ctx, const uint16_t pulse[FW_SERVO_COUNT], uint8_t period_ms);
    /* One complete frame (COBS-encoded, ending in 0x00). The HAL may drop it, never block. */
    void (*tx)(void *ctx, const uint8_t *wire, uint16_t n);
} fw_hal_t;

typedef struct {
    const fw_hal_t *hal;

    /* clock (§8) */
    uint32_t now_ms;          /* current clock, ms since reset */
    uint16_t now_frac;        /* sub-millisecond part of the clock, ticks of 0.5 us (AVR) */
    uint32_t next_period_ms;  /* start of the next pulse period whose pulse is not computed */
    uint32_t last_start_ms;   /* start of the last period whose pulse was computed */
    uint8_t period_ms;        /* servo frame period in force for the next pulse computed */
    uint16_t late_periods;    /* period updates that ran after their pulse had started */

    /* receiver */
    uint8_t rx[FW_WIRE_MAX]; /* COBS bytes of the frame being received */
    uint8_t rx_len;
    uint8_t rx_discard; /* frame too long (counted): discard up to the next 0x00 */

    /* configuration (persisted by SAVE_CALIBRATION) */
    fw_cal_t cal[FW_SERVO_COUNT];
    uint16_t step[FW_SERVO_COUNT]; /* slew step per period: max(1, max_speed * period / 1000) */
    uint16_t fs_hold_ms;    /* silence before the failsafe latches and holds (stage 1) */
    uint16_t fs_release_ms; /* silence before fs_action applies (stage 2), >= fs_hold_ms */
    uint8_t fs_action;
    uint8_t cal_from_eeprom; /* calibration in force was loaded from a valid EEPROM record */
    uint8_t rec_valid;       /* rec_seq / rec_slot name the newest valid record */
    uint8_t rec_slot;        /* 0: A, 1: B */
    uint16_t rec_seq;

    /* EEPROM save in the background (hal->eeprom_write returned 1) */
    uint8_t saving;
    uint8_t save_seq;    /* sequence number of the SAVE_CALIBRATION to answer */
    uint8_t save_slot;
    uint16_t save_rec_seq;
    uint8_t save_rec[FW_EEPROM_RECORD_LEN];

    /* boot identity */
    uint16_t boot_id;
    uint8_t reset_cause;

    /* state */
    uint8_t enabled;
    uint8_t failsafe;      /* latched until CLEAR_FAILSAFE */
    uint8_t fs_acted;      /* stage 2 reached: active_action applies until CLEAR_FAILSAFE */
    uint8_t active_action; /* the failsafe action in force when stage 2 triggered */
    uint8_t version_ok;    /* a HELLO with our protocol version was received */
    uint8_t seq_valid; /* 0: the next host frame is taken as in order (§2) */
    uint8_t last_seq;
    uint8_t at_limit; /* bit i: servo i target was clamped */
    uint16_t pulse[FW_SERVO_COUNT];  /* commanded, ticks */
    uint16_t target[FW_SERVO_COUNT]; /* ticks, always within [min, max] */
    uint16_t max_step;               /* ticks per period from the last SET_TARGETS, 0 = none */
    /* the last accepted SET_TARGETS while it defines the targets (§8): offsets before
     * direction (ticks), rates split as rate = 1000 * sp_rate_k + sp_rate_r (ticks/s, both
     * parts with the sign of the rate, so that the extrapolation needs no 32-bit division in
     * the period interrupt) and its arrival time (ms) */
    uint8_t has_setpoint;
    int16_t sp_offset[FW_SERVO_COUNT];
    int8_t sp_rate_k[FW_SERVO_COUNT];
    int16_t sp_rate_r[FW_SERVO_COUNT];
    uint32_t sp_t_rx_ms;
    uint32_t last_host_ms; /* time of the last valid host frame */

    /* counters, saturating at 0xFFFF (§4) */
    uint16_t crc_errors;
    uint16_t framing_errors;
    uint16_t dropped;
    uint16_t out_of_order;
} fw_core_t;

/* Reset: clock 0, disabled, calibration from EEPROM (or defaults), pulses at centre. `boot`
 * describes the reset (NULL: a power-on); the core derives the boot id from it. */
void fw_init(fw_core_t *c, const fw_hal_t *hal, const fw_boot_t *boot);
/* Advance the clock to now_ms (never backwards), running each period update on the way
 * (the reference model of §8; the host tests use it). */
void fw_advance(fw_core_t *c, uint32_t now_ms);
/* Move the clock to now_ms + frac_ticks / 2000 without running any period update (the AVR:
 * its period updates come from the timer through fw_period()); a clock that reached the
 * next update time stops just before it, since that update has not run yet. */
void fw_tick(fw_core_t *c, uint32_t now_ms, uint16_t frac_ticks);
/* Run the next period update: clock to its time, failsafe check, pulse update. */
void fw_period(fw_core_t *c);
/* Time (ms) of the next period update (FW_LEAD_MS before the next period start). */
uint32_t fw_next_update_ms(const fw_core_t *c);
/* Feed received bytes; frames are handled at the current clock, replies go to hal->tx. */
void fw_rx(fw_core_t *c, const uint8_t *data, size_t n);
/* The background EEPROM write started by hal->eeprom_write is over (ok: no error): the core
 * verifies the record and answers the SAVE_CALIBRATION. */
void fw_eeprom_done(fw_core_t *c, int ok);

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
