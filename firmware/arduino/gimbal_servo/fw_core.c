/*
 * fw_core.c - protocol and servo state core; see fw_core.h and PROTOCOL.md.
 *
 * Nothing in here touches hardware: pulses, outputs, EEPROM and serial bytes go through the
 * fw_hal_t callbacks. While enabled, every change of a commanded pulse happens in
 * period_update(), one slew step per servo period, so the servos never jump; only
 * PRESET_PULSES sets them directly, and only while disabled (no pulse is output), so that the
 * next ENABLE starts where the servos are. period_update() runs in the AVR's period
 * interrupt: it uses no 32-bit division (the slew steps are computed when the calibration or
 * the period changes, the extrapolation is split so that only 16-bit products remain).
 */
#include "fw_core.h"

#include <string.h>

/* ---- little-endian helpers -------------------------------------------------------------- */

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    put_u16(p, (uint16_t)v);
    put_u16(p + 2, (uint16_t)(v >> 16));
}

static void inc_sat(uint16_t *counter)
{
    if (*counter != 0xFFFFu) {
        ++*counter;
    }
}

/* ---- CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0 (§1) ---------- */

uint16_t fw_crc16(const uint8_t *data, size_t n, uint16_t crc)
{
    while (n--) {
        crc ^= (uint16_t)((uint16_t)*data++ << 8);
        for (uint8_t bit = 0; bit < 8; ++bit) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

/* ---- COBS (§1) ---------------------------------------------------------------------------- */

size_t fw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t code_at = 0; /* where the code byte of the current block goes */
    size_t o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; ++i) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) { /* full 254-byte block: no implied zero follows */
                out[code_at] = code;
                if (i + 1 == n) {
                    return o; /* canonical form: no code byte after a final full block */
                }
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int fw_cobs_decode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0 || i + code - 1u > n) {
            return -1; /* a zero inside the block, or a block running past the end */
        }
        for (uint8_t k = 1; k < code; ++k) {
            if (in[i] == 0) {
                return -1;
            }
            out[o++] = in[i++];
        }
        if (code != 0xFF && i < n) {
            out[o++] = 0; /* implied zero between blocks, not after the last one */
        }
    }
    return (int)o;
}

/* ---- output ------------------------------------------------------------------------------- */

static void send(fw_core_t *c, uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t len)
{
    uint8_t body[FW_BODY_MAX];
    uint8_t wire[FW_WIRE_MAX];
    body[0] = type;
    body[1] = seq;
    memcpy(body + 2, payload, len);
    put_u16(body + 2 + len, fw_crc16(body, 2u + len, 0xFFFFu));
    size_t n = fw_cobs_encode(body, 4u + len, wire);
    wire[n++] = 0;
    if (c->hal && c->hal->tx) {
        c->hal->tx(c->hal->ctx, wire, (uint16_t)n);
    }
}

static void send_ack(fw_core_t *c, uint8_t seq, uint8_t type) { send(c, FW_MSG_ACK, seq, &type, 1); }

static void send_nak(fw_core_t *c, uint8_t seq, uint8_t type, uint8_t code)
{
    uint8_t p[2] = {type, code};
    send(c, FW_MSG_NAK, seq, p, 2);
}

static void set_outputs(fw_core_t *c, int on)
{
    if (c->hal && c->hal->outputs) {
        c->hal->outputs(c->hal->ctx, on);
    }
}

static void publish_pulses_for(fw_core_t *c, uint8_t period_ms)
{
    if (c->hal && c->hal->pulses) {
        c->hal->pulses(c->hal->ctx, c->pulse, period_ms);
    }
}

static void publish_pulses(fw_core_t *c) { publish_pulses_for(c, c->period_ms); }

/* ---- calibration and EEPROM --------------------------------------------------------------- */

/* ticks/s * period / 1000, at least 1 tick: 12000 ticks/s -> 240 ticks (120 us) per 20 ms */
static void update_steps(fw_core_t *c)
{
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        uint16_t step = (uint16_t)(((uint32_t)c->cal[i].max_speed * c->period_ms) / 1000u);
        c->step[i] = step < 1 ? 1 : step;
    }
}

static void set_defaults(fw_core_t *c)
{
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        c->cal[i].min_pulse = FW_DEFAULT_MIN;
        c->cal[i].max_pulse = FW_DEFAULT_MAX;
        c->cal[i].centre_pulse = FW_DEFAULT_CENTRE;
        c->cal[i].direction = 1;
        c->cal[i].max_speed = FW_DEFAULT_MAX_SPEED;
    }
    c->fs_hold_ms = FW_DEFAULT_HOLD_MS;
    c->fs_release_ms = FW_DEFAULT_RELEASE_MS;
    c->fs_action = FW_FS_HOLD;
    c->period_ms = FW_PERIOD_DEFAULT_MS;
}

/* §4 SET_CALIBRATION: 0 when valid, else the NAK code (3: not a calibration, 7: outside the
 * compile-time caps). */
static uint8_t cal_check(uint16_t min, uint16_t max, uint16_t centre, int8_t dir, uint16_t speed)
{
    if (!(min < centre && centre < max) || (dir != 1 && dir != -1) || speed < 1) {
        return FW_NAK_VALUE;
    }
    if (min < FW_CAP_MIN_PULSE || max > FW_CAP_MAX_PULSE || speed > FW_CAP_MAX_SPEED) {
        return FW_NAK_CAP;
    }
    return 0;
}

/* §4 SET_FAILSAFE: 20 <= hold_ms <= release_ms <= 60000, action hold/home/release */
static int failsafe_valid(const uint8_t *p)
{
    uint16_t hold = get_u16(p), release = get_u16(p + 2);
    return hold >= FW_TIMEOUT_MIN_MS && hold <= release && release <= FW_TIMEOUT_MAX_MS &&
           p[4] <= FW_FS_RELEASE;
}

static int period_valid(uint8_t period_ms)
{
    return period_ms >= FW_PERIOD_MIN_MS && period_ms <= FW_PERIOD_MAX_MS;
}

/* hold_ms, release_ms, action: 5 bytes, as in SET_FAILSAFE */
static void put_failsafe(uint8_t *p, const fw_core_t *c)
{
    put_u16(p, c->fs_hold_ms);
    put_u16(p + 2, c->fs_release_ms);
    p[4] = c->fs_action;
}

static void get_failsafe(fw_core_t *c, const uint8_t *p)
{
    c->fs_hold_ms = get_u16(p);
    c->fs_release_ms = get_u16(p + 2);
    c->fs_action = p[4];
}

/* Per servo: min, max, centre, direction, max_speed (9 bytes, as in HELLO_REPLY). */
static void put_cal(uint8_t *p, const fw_cal_t *cal)
{
    put_u16(p, cal->min_pulse);
    put_u16(p + 2, cal->max_pulse);
    put_u16(p + 4, cal->centre_pulse);
    p[6] = (uint8_t)cal->direction;
    put_u16(p + 7, cal->max_speed);
}

static uint16_t slot_addr(uint8_t slot) { return slot ? FW_EEPROM_SLOT_B : FW_EEPROM_SLOT_A; }

/* magic, version, seq, 3 calibrations, failsafe (5), period, crc: 40 bytes */
static void build_record(const fw_core_t *c, uint8_t *rec, uint16_t seq)
{
    put_u16(rec, FW_EEPROM_MAGIC);
    rec[2] = FW_EEPROM_VERSION;
    put_u16(rec + 3, seq);
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        put_cal(rec + 5 + 9 * i, &c->cal[i]);
    }
    put_failsafe(rec + 5 + 9 * FW_SERVO_COUNT, c);
    rec[10 + 9 * FW_SERVO_COUNT] = c->period_ms;
    put_u16(rec + FW_EEPROM_RECORD_LEN - 2, fw_crc16(rec, FW_EEPROM_RECORD_LEN - 2, 0xFFFFu));
}

/* A record is valid when magic, version, CRC and every value are (values: what SET_CALIBRATION,
 * SET_FAILSAFE and SET_FRAME_PERIOD would accept, caps included). */
static int record_valid(const uint8_t *rec)
{
    if (get_u16(rec) != FW_EEPROM_MAGIC || rec[2] != FW_EEPROM_VERSION ||
        get_u16(rec + FW_EEPROM_RECORD_LEN - 2) != fw_crc16(rec, FW_EEPROM_RECORD_LEN - 2, 0xFFFFu)) {
        return 0;
    }
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        const uint8_t *p = rec + 5 + 9 * i;
        if (cal_check(get_u16(p), get_u16(p + 2), get_u16(p + 4), (int8_t)p[6], get_u16(p + 7))) {
            return 0;
        }
    }
    return failsafe_valid(rec + 5 + 9 * FW_SERVO_COUNT) &&
           period_valid(rec[10 + 9 * FW_SERVO_COUNT]);
}

static int read_record(fw_core_t *c, uint8_t slot, uint8_t *rec)
{
    return c->hal && c->hal->eeprom_read &&
           c->hal->eeprom_read(c->hal->ctx, slot_addr(slot), rec, FW_EEPROM_RECORD_LEN) == 0 &&
           record_valid(rec);
}

/* Load the newer valid record of slots A and B (sequence numbers compared mod 2^16); with
 * none valid, the defaults stay. A save interrupted by a reset leaves its slot invalid, and
 * the other slot holds the previous record. */
static void load_record(fw_core_t *c)
{
    uint8_t a[FW_EEPROM_RECORD_LEN], b[FW_EEPROM_RECORD_LEN];
    set_defaults(c);
    c->cal_from_eeprom = 0;
    c->rec_valid = 0;
    int va = read_record(c, 0, a), vb = read_record(c, 1, b);
    if (!va && !vb) {
        return;
    }
    uint8_t use_b = vb && (!va || (int16_t)(get_u16(b + 3) - get_u16(a + 3)) > 0);
    const uint8_t *rec = use_b ? b : a;
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        const uint8_t *p = rec + 5 + 9 * i;
        c->cal[i].min_pulse = get_u16(p);
        c->cal[i].max_pulse = get_u16(p + 2);
        c->cal[i].centre_pulse = get_u16(p + 4);
        c->cal[i].direction = (int8_t)p[6];
        c->cal[i].max_speed = get_u16(p + 7);
    }
    get_failsafe(c, rec + 5 + 9 * FW_SERVO_COUNT);
    c->period_ms = rec[10 + 9 * FW_SERVO_COUNT];
    c->cal_from_eeprom = 1;
    c->rec_valid = 1;
    c->rec_slot = use_b;
    c->rec_seq = get_u16(rec + 3);
}

/* Read the record back and compare: 1 when the EEPROM holds exactly `rec`. */
static int verify_record(fw_core_t *c, uint8_t slot, const uint8_t *rec)
{
    uint8_t back[FW_EEPROM_RECORD_LEN];
    return c->hal->eeprom_read &&
           c->hal->eeprom_read(c->hal->ctx, slot_addr(slot), back, sizeof back) == 0 &&
           memcmp(rec, back, sizeof back) == 0;
}

static void record_saved(fw_core_t *c, uint8_t slot, uint16_t seq)
{
    c->rec_valid = 1;
    c->rec_slot = slot;
    c->rec_seq = seq;
    c->cal_from_eeprom = 1;
}

/* SAVE_CALIBRATION: write the slot that does not hold the newest valid record. Returns 0
 * (saved), FW_NAK_EEPROM, or 0xFF (the write goes on in the background; answered later). */
static uint8_t save_record(fw_core_t *c, uint8_t seq)
{
    uint8_t slot = c->rec_valid ? (uint8_t)!c->rec_slot : 0u;
    uint16_t rec_seq = c->rec_valid ? (uint16_t)(c->rec_seq + 1u) : 1u;
    build_record(c, c->save_rec, rec_seq);
    if (!c->hal || !c->hal->eeprom_write) {
        return FW_NAK_EEPROM;
    }
    int r = c->hal->eeprom_write(c->hal->ctx, slot_addr(slot), c->save_rec, FW_EEPROM_RECORD_LEN);
    if (r == 1) {
        c->saving = 1;
        c->save_seq = seq;
        c->save_slot = slot;
        c->save_rec_seq = rec_seq;
        return 0xFF;
    }
    if (r != 0 || !verify_record(c, slot, c->save_rec)) {
        return FW_NAK_EEPROM;
    }
    record_saved(c, slot, rec_seq);
    return 0;
}

void fw_eeprom_done(fw_core_t *c, int ok)
{
    if (!c->saving) {
        return;
    }
    c->saving = 0;
    if (ok && verify_record(c, c->save_slot, c->save_rec)) {
        record_saved(c, c->save_slot, c->save_rec_seq);
        send_ack(c, c->save_seq, FW_MSG_SAVE_CALIBRATION);
    } else {
        send_nak(c, c->save_seq, FW_MSG_SAVE_CALIBRATION, FW_NAK_EEPROM);
    }
}

static uint16_t clamp_pulse(const fw_cal_t *cal, int32_t pulse)
{
    if (pulse < cal->min_pulse) {
        return cal->min_pulse;
    }
    if (pulse > cal->max_pulse) {
        return cal->max_pulse;
    }
    return (uint16_t)pulse;
}

/* ---- targets, time, failsafe, slew -------------------------------------------------------- */

/* Targets from anything but SET_TARGETS (ENABLE, HOME, CLEAR_FAILSAFE, failsafe trigger):
 * no at-limit flags, no per-setpoint max_step, no extrapolation (§8). */
static void set_targets_plain(fw_core_t *c, const uint16_t target[FW_SERVO_COUNT])
{
    memcpy(c->target, target, sizeof c->target);
    c->at_limit = 0;
    c->max_step = 0;
    c->has_setpoint = 0;
}

/* Hold where the servos are: the commanded pulses, clamped into the calibration range (a
 * pulse may lie outside it after SET_CALIBRATION; it then slews in, §8). */
static void targets_hold(fw_core_t *c)
{
    uint16_t t[FW_SERVO_COUNT];
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        t[i] = clamp_pulse(&c->cal[i], c->pulse[i]);
    }
    set_targets_plain(c, t);
}

static void targets_home(fw_core_t *c)
{
    uint16_t t[FW_SERVO_COUNT];
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        t[i] = c->cal[i].centre_pulse;
    }
    set_targets_plain(c, t);
}

/* trunc(rate * dt / 1000) for dt <= 60 ms, exactly as 32-bit C division (§8), without a
 * 32-bit division: rate = 1000 k + r with k, r of the rate's sign, so the result is
 * k dt + trunc(r dt / 1000), and |r| dt <= 59940 divides by 1000 as (x * 67109) >> 26
 * (exact for every x < 2^16, checked by test/fuzz_core.c). */
static int16_t extrapolate(int8_t k, int16_t r, uint8_t dt_ms)
{
    uint16_t ar = (uint16_t)(r < 0 ? -r : r);
    uint16_t x = (uint16_t)(ar * dt_ms);
    int16_t q = (int16_t)(((uint32_t)x * 67109u) >> 26);
    return (int16_t)(k * (int16_t)dt_ms + (r < 0 ? -q : q));
}

/* §8: target = clamp(centre + direction * (offset + trunc(rate * dt / 1000)), min, max), with
 * dt = ms from the setpoint's arrival to `t_ms` (the start of the pulse computed), at most 60. */
static void apply_setpoint(fw_core_t *c, uint32_t t_ms)
{
    uint32_t dt = t_ms - c->sp_t_rx_ms;
    uint8_t dt_ms = (uint8_t)(dt > FW_RATE_CAP_MS ? FW_RATE_CAP_MS : dt);
    c->at_limit = 0;
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        const fw_cal_t *cal = &c->cal[i];
        int32_t o = (int32_t)c->sp_offset[i] + extrapolate(c->sp_rate_k[i], c->sp_rate_r[i], dt_ms);
        int32_t want = (int32_t)cal->centre_pulse + (cal->direction > 0 ? o : -o);
        c->target[i] = clamp_pulse(cal, want);
        if (c->target[i] != want) {
            c->at_limit |= (uint8_t)(1u << i);
        }
    }
}

/* §5/§8: two stages, armed only while enabled. Silence (now - last valid host frame) >=
 * hold_ms: latch and hold where the servos are. Silence >= release_ms while latched: apply
 * the configured action once (hold: stay; home; release). */
static void failsafe_check(fw_core_t *c)
{
    if (!c->enabled) {
        return;
    }
    uint32_t silence = c->now_ms - c->last_host_ms;
    if (!c->failsafe && silence >= c->fs_hold_ms) {
        c->failsafe = 1;
        targets_hold(c); /* stop where the servos are */
    }
    if (!c->failsafe || c->fs_acted || silence < c->fs_release_ms) {
        return;
    }
    c->fs_acted = 1;
    c->active_action = c->fs_action;
    if (c->fs_action == FW_FS_HOME) {
        targets_home(c); /* slews home at a quarter of max_speed, see period_update */
    } else if (c->fs_action == FW_FS_RELEASE) {
        targets_hold(c);
        c->enabled = 0;
        set_outputs(c, 0);
    }
}

/* §5/§8: the only place a commanded pulse moves; at most `step` ticks per period, and only
 * while enabled (a released servo keeps its commanded pulse). */
static void period_update(fw_core_t *c, uint32_t start_ms)
{
    if (c->enabled) {
        if (c->has_setpoint) {
            apply_setpoint(c, start_ms);
        }
        uint8_t quarter = c->failsafe && c->fs_acted && c->active_action == FW_FS_HOME;
        for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
            uint16_t step = c->step[i];
            if (quarter) {
                step = (uint16_t)(step / 4u); /* failsafe home: quarter speed */
                if (step < 1) {
                    step = 1;
                }
            }
            if (c->max_step > 0 && c->max_step < step) {
                step = c->max_step;
            }
            uint16_t p = c->pulse[i], t = c->target[i];
            if (p < t) {
                p = (uint16_t)((t - p > step) ? p + step : t);
            } else if (p > t) {
                p = (uint16_t)((p - t > step) ? p - step : t);
            }
            c->pulse[i] = p;
        }
    }
    publish_pulses(c);
}

uint32_t fw_next_update_ms(const fw_core_t *c) { return c->next_period_ms - FW_LEAD_MS; }

void fw_period(fw_core_t *c)
{
    uint32_t start = c->next_period_ms;
    c->now_ms = start - FW_LEAD_MS;
    c->now_frac = 0;
    failsafe_check(c);
    period_update(c, start);
    c->last_start_ms = start;
    c->next_period_ms = start + c->period_ms;
}

void fw_advance(fw_core_t *c, uint32_t now_ms)
{
    if ((int32_t)(now_ms - c->now_ms) < 0) {
        return; /* never backwards */
    }
    while ((int32_t)(now_ms - fw_next_update_ms(c)) >= 0) {
        fw_period(c);
    }
    c->now_ms = now_ms;
    c->now_frac = 0;
    failsafe_check(c);
}

void fw_tick(fw_core_t *c, uint32_t now_ms, uint16_t frac_ticks)
{
    uint32_t due = fw_next_update_ms(c);
    if ((int32_t)(now_ms - due) >= 0) {
        now_ms = due - 1u; /* that update has not run yet: the bytes come before it */
        frac_ticks = 1999u;
    }
    if ((int32_t)(now_ms - c->now_ms) < 0 || (now_ms == c->now_ms && frac_ticks < c->now_frac)) {
        return; /* never backwards */
    }
    c->now_ms = now_ms;
    c->now_frac = frac_ticks;
    failsafe_check(c);
}

/* ---- message handling --------------------------------------------------------------------- */

static void send_hello_reply(fw_core_t *c, uint8_t seq)
{
    uint8_t p[21 + 9 * FW_SERVO_COUNT]; /* 48 bytes */
    p[0] = FW_PROTOCOL_VERSION;
    p[1] = FW_VERSION_MAJOR;
    p[2] = FW_VERSION_MINOR;
    p[3] = FW_VERSION_PATCH;
    p[4] = FW_SERVO_COUNT;
    p[5] = (uint8_t)((c->enabled ? FW_HELLO_ENABLED : 0) | (c->failsafe ? FW_HELLO_FAILSAFE : 0) |
                     (c->cal_from_eeprom ? FW_HELLO_CAL_EEPROM : 0));
    put_failsafe(p + 6, c);
    p[11] = c->period_ms;
    put_u16(p + 12, c->boot_id);
    p[14] = c->reset_cause;
    put_u16(p + 15, FW_CAP_MIN_PULSE);
    put_u16(p + 17, FW_CAP_MAX_PULSE);
    put_u16(p + 19, FW_CAP_MAX_SPEED);
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        put_cal(p + 21 + 9 * i, &c->cal[i]);
    }
    send(c, FW_MSG_HELLO_REPLY, seq, p, sizeof p);
}

static void send_status(fw_core_t *c, uint8_t seq, const uint8_t *stamp)
{
    uint8_t p[32];
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        put_u16(p + 2 * i, c->pulse[i]);
    }
    p[6] = (uint8_t)((c->enabled ? FW_STATUS_ENABLED : 0) | (c->failsafe ? FW_STATUS_FAILSAFE : 0) |
                     (uint8_t)((c->at_limit & 0x07u) << 2) |
                     (c->cal_from_eeprom ? FW_STATUS_CAL_EEPROM : 0) |
                     (c->fs_acted ? FW_STATUS_FS_ACTION : 0) | (c->saving ? FW_STATUS_SAVING : 0));
    put_u16(p + 7, c->crc_errors);
    put_u16(p + 9, c->framing_errors);
    put_u16(p + 11, c->dropped);
    put_u16(p + 13, c->out_of_order);
    put_u32(p + 15, c->now_ms);
    put_u16(p + 19, c->now_frac);
    /* the next period start after now: the last one computed, unless it has begun */
    uint32_t next = (int32_t)(c->now_ms - c->last_start_ms) < 0 ? c->last_start_ms : c->next_period_ms;
    p[21] = (uint8_t)(next - c->now_ms);
    p[22] = c->period_ms;
    put_u16(p + 23, c->boot_id);
    p[25] = c->reset_cause;
    put_u16(p + 26, c->late_periods);
    if (stamp) {
        memcpy(p + 28, stamp, 4);
    } else {
        memset(p + 28, 0, 4);
    }
    send(c, FW_MSG_STATUS, seq, p, sizeof p);
}

/* §2: returns 1 if the frame is in order (or after losses), 0 if out of order. The first
 * frame after reset and every HELLO are in order. */
static int track_seq(fw_core_t *c, uint8_t type, uint8_t seq)
{
    if (!c->seq_valid || type == FW_MSG_HELLO) {
        c->seq_valid = 1;
        c->last_seq = seq;
        return 1;
    }
    uint8_t d = (uint8_t)(seq - c->last_seq);
    if (d == 0 || d > 128) {
        inc_sat(&c->out_of_order);
        return 0; /* keep last_seq: the newest frame seen stays the reference */
    }
    for (uint8_t k = 1; k < d; ++k) {
        inc_sat(&c->dropped);
    }
    c->last_seq = seq;
    return 1;
}

static int length_ok(uint8_t type, uint8_t len)
{
    switch (type) {
    case FW_MSG_HELLO:
        return len >= 1; /* extra bytes ignored: a newer host still learns our version */
    case FW_MSG_SET_TARGETS:
        return len == 6 || len == 8 || len == 14;
    case FW_MSG_PING:
        return len <= 8;
    case FW_MSG_GET_STATUS:
        return len == 0 || len == 4; /* optional host stamp, echoed in STATUS */
    case FW_MSG_SET_CALIBRATION:
        return len == 10;
    case FW_MSG_SET_FAILSAFE:
        return len == 5;
    case FW_MSG_SET_FRAME_PERIOD:
        return len == 1;
    case FW_MSG_PRESET_PULSES:
        return len == 6;
    default:
        return len == 0;
    }
}

static void handle_set_targets(fw_core_t *c, const uint8_t *p, uint8_t len, int in_order)
{
    if (!in_order) {
        return; /* stale setpoint: never overrides a newer one, not answered */
    }
    c->has_setpoint = 1;
    c->sp_t_rx_ms = c->now_ms;
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        int16_t rate = (len == 14) ? (int16_t)get_u16(p + 8 + 2 * i) : 0;
        c->sp_offset[i] = (int16_t)get_u16(p + 2 * i);
        c->sp_rate_k[i] = (int8_t)(rate / 1000); /* C division: both parts keep the sign */
        c->sp_rate_r[i] = (int16_t)(rate % 1000);
    }
    apply_setpoint(c, c->now_ms);
    c->max_step = (len >= 8) ? get_u16(p + 6) : 0;
}

/* §4 PRESET_PULSES, while disabled (checked by the caller): the commanded pulses and the
 * targets become centre + direction * offset, clamped into the calibration range, exactly as
 * a 6-byte SET_TARGETS sets the targets (at-limit flags included; the range lies inside the
 * mechanical caps, since no calibration outside them is ever taken), but without a setpoint
 * left to recompute: the next ENABLE starts from where the host says the servos are and
 * moves nothing. The only change of a commanded pulse outside period_update(): no pulse is
 * output while disabled. */
static void handle_preset_pulses(fw_core_t *c, const uint8_t *p)
{
    handle_set_targets(c, p, 6, 1);
    c->has_setpoint = 0;
    memcpy(c->pulse, c->target, sizeof c->pulse);
    /* Into the pulse registers now, not at the next period update: an ENABLE before that
     * update would otherwise switch the outputs on with the old widths (the centres after a
     * reset) for one period. The period is the one of the pulse computed last, whose TOP the
     * next BOTTOM loads: a SET_FRAME_PERIOD since then applies from the next update on. */
    publish_pulses_for(c, (uint8_t)(c->next_period_ms - c->last_start_ms));
}

/* Returns the NAK code, or 0 when accepted. */
static uint8_t handle_set_calibration(fw_core_t *c, const uint8_t *p)
{
    uint8_t servo = p[0];
    uint16_t min = get_u16(p + 1), max = get_u16(p + 3), centre = get_u16(p + 5);
    int8_t dir = (int8_t)p[7];
    uint16_t speed = get_u16(p + 8);
    if (servo >= FW_SERVO_COUNT) {
        return FW_NAK_VALUE;
    }
    uint8_t nak = cal_check(min, max, centre, dir, speed);
    if (nak) {
        return nak;
    }
    fw_cal_t *cal = &c->cal[servo];
    cal->min_pulse = min;
    cal->max_pulse = max;
    cal->centre_pulse = centre;
    cal->direction = dir;
    cal->max_speed = speed;
    update_steps(c);
    /* §4: clamp only the target; the commanded pulse moves into the new range through the
     * slew limiter in period_update (never a jump) */
    uint16_t t = clamp_pulse(cal, c->target[servo]);
    if (t != c->target[servo]) {
        c->target[servo] = t;
        c->at_limit |= (uint8_t)(1u << servo);
    }
    return 0;
}

static void handle_frame(fw_core_t *c, const uint8_t *body, uint8_t body_len)
{
    uint8_t type = body[0], seq = body[1];
    const uint8_t *p = body + 2;
    uint8_t len = (uint8_t)(body_len - 4u);
    uint8_t nak = 0;

    c->last_host_ms = c->now_ms; /* §5: any valid frame restarts the silence timer */
    int in_order = track_seq(c, type, seq);

    /* §4 check order: type, version, length, state, values */
    if (type == 0 || type > FW_MSG_HOST_MAX) {
        send_nak(c, seq, type, FW_NAK_UNKNOWN_TYPE);
        return;
    }
    if (!c->version_ok && (type == FW_MSG_SET_TARGETS || type == FW_MSG_ENABLE ||
                           type == FW_MSG_HOME || type == FW_MSG_PRESET_PULSES)) {
        send_nak(c, seq, type, FW_NAK_VERSION);
        return;
    }
    if (!length_ok(type, len)) {
        send_nak(c, seq, type, FW_NAK_LENGTH);
        return;
    }

    switch (type) {
    case FW_MSG_HELLO:
        c->version_ok = (p[0] == FW_PROTOCOL_VERSION);
        send_hello_reply(c, seq);
        return;
    case FW_MSG_SET_TARGETS:
        if (!c->enabled || c->failsafe) {
            send_nak(c, seq, type, FW_NAK_STATE);
        } else {
            handle_set_targets(c, p, len, in_order);
        }
        return; /* accepted setpoints are not answered */
    case FW_MSG_ENABLE:
        if (c->failsafe) {
            nak = FW_NAK_STATE;
            break;
        }
        /* §4: start from the last commanded pulse; nothing moves until a setpoint */
        c->enabled = 1;
        targets_hold(c);
        set_outputs(c, 1);
        break;
    case FW_MSG_DISABLE:
        c->enabled = 0; /* the commanded pulse is kept */
        set_outputs(c, 0);
        break;
    case FW_MSG_HOME:
        if (!c->enabled || c->failsafe) {
            nak = FW_NAK_STATE;
            break;
        }
        targets_home(c);
        break;
    case FW_MSG_SET_CALIBRATION:
        nak = handle_set_calibration(c, p);
        break;
    case FW_MSG_SAVE_CALIBRATION:
        if (c->saving) {
            nak = FW_NAK_STATE; /* the previous save is still being written */
            break;
        }
        nak = save_record(c, seq);
        if (nak == 0xFF) {
            return; /* answered by fw_eeprom_done() */
        }
        break;
    case FW_MSG_GET_STATUS:
        send_status(c, seq, len == 4 ? p : NULL);
        return;
    case FW_MSG_PING:
        send(c, FW_MSG_PONG, seq, p, len);
        return;
    case FW_MSG_CLEAR_FAILSAFE:
        /* §5: continue from where the servos are, never towards an old target */
        c->failsafe = 0;
        c->fs_acted = 0;
        targets_hold(c);
        break;
    case FW_MSG_SET_FAILSAFE:
        if (!failsafe_valid(p)) {
            nak = FW_NAK_VALUE;
            break;
        }
        get_failsafe(c, p);
        break;
    case FW_MSG_SET_FRAME_PERIOD:
        if (!period_valid(p[0])) {
            nak = FW_NAK_VALUE;
            break;
        }
        /* from the next pulse computed on; the speed limit stays the same in ticks/s */
        c->period_ms = p[0];
        update_steps(c);
        break;
    case FW_MSG_PRESET_PULSES:
        /* enabled: SET_TARGETS is the way (slew-limited). Latched: the firmware's own pulses
         * are where it left the servos; CLEAR_FAILSAFE first (it does not enable). */
        if (c->enabled || c->failsafe) {
            nak = FW_NAK_STATE;
            break;
        }
        handle_preset_pulses(c, p);
        break;
    default:
        break;
    }
    if (nak) {
        send_nak(c, seq, type, nak);
    } else {
        send_ack(c, seq, type);
    }
}

/* A complete COBS block (without its 0x00) arrived. */
static void end_of_frame(fw_core_t *c)
{
    uint8_t body[FW_WIRE_MAX];
    int n = fw_cobs_decode(c->rx, c->rx_len, body);
    if (n < (int)FW_BODY_MIN || n > (int)FW_BODY_MAX) {
        inc_sat(&c->framing_errors);
        return;
    }
    uint16_t got = get_u16(body + n - 2);
    if (got != fw_crc16(body, (size_t)n - 2u, 0xFFFFu)) {
        inc_sat(&c->crc_errors);
        return;
    }
    handle_frame(c, body, (uint8_t)n);
}

void fw_rx(fw_core_t *c, const uint8_t *data, size_t n)
{
    for (size_t i = 0; i < n; ++i) {
        uint8_t b = data[i];
        if (b == 0) {
            if (!c->rx_discard && c->rx_len > 0) {
                end_of_frame(c); /* a lone 0x00 is a flush, not an error (§1) */
            }
            c->rx_len = 0;
            c->rx_discard = 0;
        } else if (c->rx_discard) {
            continue;
        } else if (c->rx_len < FW_WIRE_MAX - 1u) {
            c->rx[c->rx_len++] = b;
        } else {
            /* §1: a 46th byte without delimiter is one framing error; resync on the next 0x00 */
            inc_sat(&c->framing_errors);
            c->rx_len = 0;
            c->rx_discard = 1;
        }
    }
}

/* ---- reset ------------------------------------------------------------------------------- */

/* Boot id (§4): the high byte counts cold boots (power-on, RAM lost) in EEPROM, the low byte
 * counts warm resets since, in RAM; consecutive boots never share an id. */
static void make_boot_id(fw_core_t *c, const fw_boot_t *boot)
{
    if (boot && boot->warm) {
        c->boot_id = (uint16_t)((boot->prev_boot_id & 0xFF00u) | ((boot->prev_boot_id + 1u) & 0xFFu));
        return;
    }
    uint8_t cold = 0xFF; /* erased */
    if (c->hal && c->hal->eeprom_read) {
        c->hal->eeprom_read(c->hal->ctx, FW_EEPROM_BOOT_ADDR, &cold, 1);
    }
    cold = (uint8_t)(cold + 1u);
    if (c->hal && c->hal->eeprom_write) {
        c->hal->eeprom_write(c->hal->ctx, FW_EEPROM_BOOT_ADDR, &cold, 1); /* synchronous at init */
    }
    c->boot_id = (uint16_t)((uint16_t)cold << 8);
}

void fw_init(fw_core_t *c, const fw_hal_t *hal, const fw_boot_t *boot)
{
    memset(c, 0, sizeof *c);
    c->hal = hal;
    c->reset_cause = boot ? boot->cause : (uint8_t)FW_RESET_POWER_ON;
    make_boot_id(c, boot);
    load_record(c);
    update_steps(c);
    c->next_period_ms = c->period_ms; /* period 0 starts at 0 with the centre pulses */
    c->last_start_ms = 0;
    c->version_ok = 0; /* §4: SET_TARGETS, ENABLE and HOME need a HELLO of our version first */
    for (uint8_t i = 0; i < FW_SERVO_COUNT; ++i) {
        c->pulse[i] = c->cal[i].centre_pulse;
        c->target[i] = c->pulse[i];
    }
    set_outputs(c, 0);
    publish_pulses(c);
}
