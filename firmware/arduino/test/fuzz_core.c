/*
 * fuzz_core.c - bounded random-input test of fw_core's receiver (run under ASan/UBSan).
 *
 *   fuzz_core [ITERATIONS [SEED]]     defaults 20000 and 1; prints one summary line
 *
 * Feeds a seeded mix of valid host frames, mutated frames (bit flips, inserted, deleted and
 * duplicated bytes, truncation, missing delimiters) and raw noise, with the clock advancing
 * at random, and checks after every delimiter-terminated segment:
 *   - a segment that an independent reference decoder rejects (framing, length, CRC) changes
 *     neither the setpoint (targets, max_step, extrapolation) nor enabled/failsafe, and
 *     nothing is sent in reply; a CRC-valid SET_TARGETS of a wrong length does not change the
 *     setpoint either;
 *   - every reply is one well-formed firmware frame (type >= 0x80, CRC ok, <= 54 bytes);
 *   - commanded pulses stay inside the calibration range and, while enabled (what the pins
 *     show), move at most one slew step per period (except the re-clamp that SET_CALIBRATION
 *     specifies), and inside the mechanical caps always; the slew step is never above the
 *     speed cap;
 *   - PRESET_PULSES moves the pulses only while disabled and not latched (after a HELLO of
 *     our version), to centre + direction * offset clamped into the calibration range, with
 *     targets equal and at-limit flags where clamped (computed here independently); else
 *     it changes nothing;
 *   - counters never decrease.
 * EEPROM writes of SAVE_CALIBRATION go on "in the background" half of the time (the AVR's
 * way: hal->eeprom_write returns 1, fw_eeprom_done() a few segments later), and an
 * interrupted save (a reset while it is under way) must leave the previous record loadable.
 * Also checks the division-free extrapolation against 32-bit C division for every rate and
 * dt, and the calls the AVR makes (fw_tick between period updates) against fw_advance.
 * No crash and no hang are checked by the sanitizers and by finishing.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../gimbal_servo/fw_core.h"

#define EEPROM_SIZE 1024u

static uint64_t rng_state;

static uint32_t rnd(void) /* xorshift64* */
{
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (uint32_t)((rng_state * 2685821657736338717ull) >> 32);
}

static uint32_t rnd_below(uint32_t n) { return n ? rnd() % n : 0; }

/* ---- independent reference: table-driven CRC, straightforward COBS ------------------------ */

static uint16_t crc_table[256];

static void crc_init(void)
{
    for (unsigned i = 0; i < 256; ++i) {
        uint16_t c = (uint16_t)(i << 8);
        for (int b = 0; b < 8; ++b) {
            c = (uint16_t)((c & 0x8000) ? (c << 1) ^ 0x1021 : c << 1);
        }
        crc_table[i] = c;
    }
}

static uint16_t ref_crc(const uint8_t *d, size_t n)
{
    uint16_t c = 0xFFFF;
    for (size_t i = 0; i < n; ++i) {
        c = (uint16_t)((c << 8) ^ crc_table[((c >> 8) ^ d[i]) & 0xFF]);
    }
    return c;
}

/* Returns the decoded length or -1. */
static int ref_cobs_decode(const uint8_t *in, size_t n, uint8_t *out)
{
    size_t i = 0, o = 0;
    while (i < n) {
        size_t code = in[i];
        if (code == 0 || i + code > n) {
            return -1;
        }
        for (size_t k = i + 1; k < i + code; ++k) {
            if (in[k] == 0) {
                return -1;
            }
            out[o++] = in[k];
        }
        i += code;
        if (code != 0xFF && i < n) {
            out[o++] = 0;
        }
    }
    return (int)o;
}

/* ---- harness ------------------------------------------------------------------------------ */

typedef struct {
    uint8_t eeprom[EEPROM_SIZE];
    uint8_t out[4096];
    size_t out_len;
    int frames_out;
    int bad_reply;
    uint16_t last_pulse[FW_SERVO_COUNT];
    uint8_t last_period_ms; /* the period given with them */
    int have_last;
    fw_core_t *core;
    long violations;
} sim_t;

static sim_t sim;
static fw_core_t core;

static void fail(const char *what, long seg)
{
    if (sim.violations++ < 10) {
        printf("violation at segment %ld: %s\n", seg, what);
    }
}

static int eeprom_read(void *ctx, uint16_t a, uint8_t *b, uint16_t n)
{
    (void)ctx;
    if ((size_t)a + n > EEPROM_SIZE) {
        return -1;
    }
    memcpy(b, sim.eeprom + a, n);
    return 0;
}

/* Background writes: the bytes land one per fuzz iteration (bg_*), fw_eeprom_done() after. */
static int bg_async;            /* 1: the next SAVE is written in the background */
static uint8_t bg_buf[64];
static uint16_t bg_addr;
static int bg_len, bg_pos;

static int eeprom_write(void *ctx, uint16_t a, const uint8_t *b, uint16_t n)
{
    (void)ctx;
    if ((size_t)a + n > EEPROM_SIZE) {
        return -1;
    }
    if (bg_async && n > 1 && n <= sizeof bg_buf && bg_len == 0) {
        memcpy(bg_buf, b, n);
        bg_addr = a;
        bg_len = n;
        bg_pos = 0;
        return 1;
    }
    memcpy(sim.eeprom + a, b, n);
    return 0;
}

static void tx(void *ctx, const uint8_t *w, uint16_t n)
{
    (void)ctx;
    uint8_t body[64];
    int m = (n >= 2 && n <= FW_WIRE_MAX && w[n - 1] == 0 && memchr(w, 0, n - 1) == NULL)
                ? ref_cobs_decode(w, n - 1u, body)
                : -1;
    if (m < 4 || m > (int)FW_BODY_MAX || body[0] < 0x80 ||
        ref_crc(body, (size_t)m - 2) != (uint16_t)(body[m - 2] | (body[m - 1] << 8))) {
        sim.bad_reply = 1;
    }
    if (sim.out_len + n <= sizeof sim.out) {
        memcpy(sim.out + sim.out_len, w, n);
        sim.out_len += n;
    }
    sim.frames_out++;
}

static long cur_seg;

static void pulses(void *ctx, const uint16_t p[FW_SERVO_COUNT], uint8_t period_ms)
{
    (void)ctx;
    if (period_ms < FW_PERIOD_MIN_MS || period_ms > FW_PERIOD_MAX_MS) {
        fail("period outside 3..20 ms", cur_seg);
    }
    if (sim.core->enabled && sim.core->has_setpoint) {
        /* the extrapolated target, by plain 32-bit C division (§8); called from fw_period(),
         * whose pulse starts at next_period_ms */
        uint32_t dt = sim.core->next_period_ms - sim.core->sp_t_rx_ms;
        if (dt > FW_RATE_CAP_MS) {
            dt = FW_RATE_CAP_MS;
        }
        for (unsigned i = 0; i < FW_SERVO_COUNT; ++i) {
            const fw_cal_t *cal = &sim.core->cal[i];
            int32_t rate = 1000 * sim.core->sp_rate_k[i] + sim.core->sp_rate_r[i];
            int32_t o = sim.core->sp_offset[i] + (rate * (int32_t)dt) / 1000;
            int32_t want = cal->centre_pulse + cal->direction * o;
            int32_t t = want < cal->min_pulse ? cal->min_pulse : want > cal->max_pulse ? cal->max_pulse : want;
            if (sim.core->target[i] != t) {
                fail("extrapolated target differs from 32-bit division", cur_seg);
            }
        }
    }
    for (unsigned i = 0; i < FW_SERVO_COUNT; ++i) {
        const fw_cal_t *cal = &sim.core->cal[i];
        /* a pulse may lie outside the range after SET_CALIBRATION, but only on its way in */
        if (sim.have_last && ((p[i] < cal->min_pulse && p[i] < sim.last_pulse[i]) ||
                              (p[i] > cal->max_pulse && p[i] > sim.last_pulse[i]))) {
            fail("pulse moved away from the calibration range", cur_seg);
        }
        if (p[i] < FW_CAP_MIN_PULSE || p[i] > FW_CAP_MAX_PULSE) {
            fail("pulse outside the mechanical caps", cur_seg);
        }
        /* the step of the period that produced this pulse: its period is the one in force
         * before a SET_FRAME_PERIOD in the same segment, so allow the larger of the two */
        uint32_t step = (uint32_t)cal->max_speed * FW_PERIOD_MAX_MS / 1000u;
        if (step < 1) {
            step = 1;
        }
        if (step > (uint32_t)FW_CAP_MAX_SPEED * FW_PERIOD_MAX_MS / 1000u) {
            fail("slew step above the speed cap", cur_seg);
        }
        uint32_t d = p[i] > sim.last_pulse[i] ? p[i] - sim.last_pulse[i] : sim.last_pulse[i] - p[i];
        /* disabled, nothing is output: PRESET_PULSES may set any pulse in the range; the
         * first pulse after ENABLE is then compared with it */
        if (sim.have_last && sim.core->enabled && d > step) {
            fail("pulse moved more than one slew step in a period", cur_seg);
        }
        sim.last_pulse[i] = p[i];
    }
    sim.last_period_ms = period_ms;
    sim.have_last = 1;
}

static const fw_hal_t hal = {NULL, eeprom_read, eeprom_write, NULL, pulses, tx};

/* ---- frame generation --------------------------------------------------------------------- */

static uint8_t host_seq;

/* A valid host frame (wire, with delimiter) of a random type, mostly SET_TARGETS. */
static size_t make_frame(uint8_t *wire)
{
    static const uint8_t types[] = {2, 2, 2, 2, 2, 2, 3, 3, 8, 9, 10, 1, 4, 5, 6, 11, 7, 12, 8,
                                    13, 13, 0x80, 0x42};
    uint8_t body[FW_BODY_MAX];
    uint8_t type = types[rnd_below(sizeof types)];
    uint8_t len;
    switch (type) {
    case 2: {
        static const uint8_t lens[] = {6, 8, 14, 14, 6, 7, 0, 12};
        len = lens[rnd_below(sizeof lens)];
        break;
    }
    case 1:
        len = 1;
        break;
    case 6:
        len = 10;
        break;
    case 11:
        len = 5;
        break;
    case 12:
        len = rnd_below(8) ? 1 : (uint8_t)rnd_below(3);
        break;
    case 13:
        len = rnd_below(6) ? 6 : (uint8_t)rnd_below(9); /* PRESET_PULSES, sometimes bad lengths */
        break;
    case 8:
        len = rnd_below(2) ? 4 : 0; /* GET_STATUS with and without a host stamp */
        break;
    case 9:
        len = (uint8_t)rnd_below(10);
        break;
    default:
        len = rnd_below(8) ? 0 : (uint8_t)rnd_below(5);
        break;
    }
    body[0] = type;
    body[1] = host_seq;
    host_seq = (uint8_t)(host_seq + (rnd_below(10) ? 1 : rnd_below(256)));
    for (uint8_t i = 0; i < len; ++i) {
        body[2 + i] = (uint8_t)rnd();
    }
    if (type == 1) {
        body[2] = rnd_below(4) ? FW_PROTOCOL_VERSION : (uint8_t)rnd(); /* mostly the right version */
    }
    if (type == 11 && rnd_below(2)) { /* keep the failsafe out of the way half of the time */
        body[2] = 0x60;
        body[3] = 0xEA; /* hold 60000 ms */
        body[4] = 0x60;
        body[5] = 0xEA; /* release 60000 ms */
        body[6] = (uint8_t)rnd_below(3);
    }
    if (type == 12 && len == 1 && rnd_below(4)) {
        body[2] = (uint8_t)(1 + rnd_below(22)); /* mostly around the valid 3..20 ms */
    }
    if (type == 6 && rnd_below(2)) { /* a plausible calibration, sometimes beyond the caps */
        uint16_t mn = (uint16_t)(800 + rnd_below(2000)), ce = (uint16_t)(mn + 1 + rnd_below(1000));
        uint16_t mx = (uint16_t)(ce + 1 + rnd_below(5400u - ce));
        body[2] = (uint8_t)rnd_below(3);
        body[3] = (uint8_t)mn;
        body[4] = (uint8_t)(mn >> 8);
        body[5] = (uint8_t)mx;
        body[6] = (uint8_t)(mx >> 8);
        body[7] = (uint8_t)ce;
        body[8] = (uint8_t)(ce >> 8);
        body[9] = rnd_below(2) ? 1 : 0xFF;
        uint16_t sp = (uint16_t)(rnd_below(4) ? 1 + rnd_below(FW_CAP_MAX_SPEED + 2000u) : rnd());
        body[10] = (uint8_t)sp;
        body[11] = (uint8_t)(sp >> 8);
    }
    uint16_t crc = ref_crc(body, 2u + len);
    body[2 + len] = (uint8_t)crc;
    body[3 + len] = (uint8_t)(crc >> 8);
    size_t n = fw_cobs_encode(body, 4u + len, wire);
    wire[n++] = 0;
    return n;
}

/* Corrupt a frame in place; returns the new length (buffer has room for +8). */
static size_t mutate(uint8_t *w, size_t n)
{
    switch (rnd_below(7)) {
    case 0: /* flip 1..3 bits */
    case 1:
        for (uint32_t k = 0, m = 1 + rnd_below(3); k < m; ++k) {
            w[rnd_below((uint32_t)n)] ^= (uint8_t)(1u << rnd_below(8));
        }
        return n;
    case 2: /* delete a byte */
        if (n > 1) {
            size_t i = rnd_below((uint32_t)n);
            memmove(w + i, w + i + 1, n - i - 1);
            return n - 1;
        }
        return n;
    case 3: { /* insert a byte */
        size_t i = rnd_below((uint32_t)n + 1);
        memmove(w + i + 1, w + i, n - i);
        w[i] = (uint8_t)rnd();
        return n + 1;
    }
    case 4: /* truncate (maybe losing the delimiter) */
        return rnd_below((uint32_t)n + 1);
    case 5: /* duplicate a stretch */
        if (n > 4) {
            size_t i = rnd_below((uint32_t)n - 4), k = 1 + rnd_below(4);
            memmove(w + i + k, w + i, n - i);
            return n + k;
        }
        return n;
    default: /* random byte */
        w[rnd_below((uint32_t)n)] = (uint8_t)rnd();
        return n;
    }
}

/* ---- main --------------------------------------------------------------------------------- */

typedef struct {
    uint8_t enabled, failsafe, has_setpoint;
    uint16_t target[FW_SERVO_COUNT], max_step, pulse[FW_SERVO_COUNT];
    int16_t sp_offset[FW_SERVO_COUNT], sp_rate_r[FW_SERVO_COUNT];
    int8_t sp_rate_k[FW_SERVO_COUNT];
    uint32_t sp_t_rx_ms;
} snap_t;

static void snap(snap_t *s)
{
    memset(s, 0, sizeof *s);
    s->enabled = core.enabled;
    s->failsafe = core.failsafe;
    s->has_setpoint = core.has_setpoint;
    memcpy(s->target, core.target, sizeof s->target);
    memcpy(s->pulse, core.pulse, sizeof s->pulse);
    s->max_step = core.max_step;
    memcpy(s->sp_offset, core.sp_offset, sizeof s->sp_offset);
    memcpy(s->sp_rate_k, core.sp_rate_k, sizeof s->sp_rate_k);
    memcpy(s->sp_rate_r, core.sp_rate_r, sizeof s->sp_rate_r);
    s->sp_t_rx_ms = core.sp_t_rx_ms;
}

/* Every rate (ticks/s) at several dt, and every dt at many rates: the period update's target
 * equals centre + trunc(rate * dt / 1000) computed with 32-bit division. */
static long check_extrapolation(void)
{
    static const uint8_t dts[] = {0, 1, 7, 13, 19, 20, 33, 59, 60};
    long bad = 0;
    uint8_t setpoint[14] = {0};
    for (int32_t rate = -32768; rate <= 32767; ++rate) {
        int all_dt = (rate % 97) == 0;
        for (uint8_t k = 0; k < (all_dt ? 61 : sizeof dts); ++k) {
            uint8_t dt = all_dt ? k : dts[k];
            fw_init(&core, NULL, NULL);
            core.enabled = 1;
            core.version_ok = 1;
            core.cal[0].min_pulse = 900; /* wide: |rate * 60 / 1000| <= 1967 is never clamped */
            core.cal[0].max_pulse = 5100;
            setpoint[8] = (uint8_t)rate;
            setpoint[9] = (uint8_t)((uint16_t)rate >> 8);
            (void)setpoint;
            core.has_setpoint = 1;
            core.sp_offset[0] = 0;
            core.sp_rate_k[0] = (int8_t)(rate / 1000);
            core.sp_rate_r[0] = (int16_t)(rate % 1000);
            core.sp_t_rx_ms = core.next_period_ms - dt;
            fw_period(&core);
            if (core.target[0] != 3000 + (rate * dt) / 1000) {
                if (bad++ < 5) {
                    printf("extrapolation: rate %ld dt %u: target %u, expected %ld\n", (long)rate,
                           dt, core.target[0], (long)(3000 + (rate * dt) / 1000));
                }
            }
        }
    }
    return bad;
}

/* A CRC-valid PRESET_PULSES of 6 bytes: taken only after a HELLO of our version, while
 * disabled and not latched, as centre + direction * offset clamped into the calibration
 * (computed here from the calibration in force); otherwise nothing changes. */
static void check_preset(const snap_t *before, const snap_t *after, uint8_t version_ok,
                         const uint8_t *payload, long seg)
{
    if (!version_ok || before->enabled || before->failsafe) {
        if (memcmp(before, after, sizeof *before) != 0) {
            fail("a refused PRESET_PULSES changed the state", seg);
        }
        return;
    }
    uint8_t lim = 0;
    for (unsigned i = 0; i < FW_SERVO_COUNT; ++i) {
        const fw_cal_t *cal = &core.cal[i];
        int32_t o = (int16_t)(payload[2 * i] | (payload[2 * i + 1] << 8));
        int32_t want = cal->centre_pulse + cal->direction * o;
        int32_t p = want < cal->min_pulse ? cal->min_pulse : want > cal->max_pulse ? cal->max_pulse : want;
        if (p != want) {
            lim |= (uint8_t)(1u << i);
        }
        if (after->pulse[i] != p || after->target[i] != p) {
            fail("PRESET_PULSES: pulse or target not the clamped offset", seg);
        }
        if (p < (int32_t)FW_CAP_MIN_PULSE || p > (int32_t)FW_CAP_MAX_PULSE) {
            fail("PRESET_PULSES: pulse outside the mechanical caps", seg);
        }
    }
    if (core.at_limit != lim || after->enabled || after->has_setpoint || after->max_step) {
        fail("PRESET_PULSES: at-limit flags, enabled or setpoint wrong", seg);
    }
    /* the HAL got them at once (the AVR loads them into OCR1x, so that an ENABLE before the
     * next period update does not output the old widths), with the length of the period
     * whose pulse was computed last (its TOP is what the next BOTTOM loads) */
    if (memcmp(sim.last_pulse, after->pulse, sizeof sim.last_pulse) != 0 ||
        sim.last_period_ms != (uint8_t)(core.next_period_ms - core.last_start_ms)) {
        fail("PRESET_PULSES: not handed to the HAL at once with the period in force", seg);
    }
}

static uint8_t last_good[FW_EEPROM_RECORD_LEN]; /* the slot content of the last completed save */
static int have_good;

static void note_saved(void)
{
    memcpy(last_good, sim.eeprom + (core.rec_slot ? FW_EEPROM_SLOT_B : FW_EEPROM_SLOT_A),
           sizeof last_good);
    have_good = 1;
}

int main(int argc, char **argv)
{
    long iterations = argc > 1 ? atol(argv[1]) : 20000;
    unsigned long seed = argc > 2 ? strtoul(argv[2], NULL, 0) : 1;
    rng_state = 0x9E3779B97F4A7C15ull ^ seed;
    crc_init();
    memset(sim.eeprom, 0xFF, sizeof sim.eeprom);
    sim.core = &core;
    long bad_extrapolation = check_extrapolation();
    if (bad_extrapolation) {
        sim.violations += bad_extrapolation;
    }
    fw_init(&core, &hal, NULL);
    long mid_save_resets = 0, saves_done = 0;
    uint16_t last_counters[4] = {0, 0, 0, 0};

    /* stream of bytes; the reference splits it where the core does */
    static uint8_t stream[256];
    uint8_t ref_buf[64];
    size_t ref_len = 0;
    int ref_discard = 0;
    uint32_t now = 0;
    long segments = 0, valid = 0, invalid = 0, accepted_setpoints = 0, presets = 0;

    for (long it = 0; it < iterations; ++it) {
        size_t n;
        uint32_t kind = rnd_below(10);
        if (rnd_below(12) == 0) {
            /* keep it lively: flush, CLEAR_FAILSAFE, ENABLE (after failsafes and DISABLEs);
             * a third of the time the re-arm after a reset: DISABLE, CLEAR_FAILSAFE,
             * PRESET_PULSES somewhere in the range, ENABLE */
            static const uint8_t plain[] = {FW_MSG_CLEAR_FAILSAFE, FW_MSG_ENABLE};
            static const uint8_t rearm[] = {FW_MSG_DISABLE, FW_MSG_CLEAR_FAILSAFE,
                                            FW_MSG_PRESET_PULSES, FW_MSG_ENABLE};
            int with_preset = rnd_below(3) == 0;
            const uint8_t *seqn = with_preset ? rearm : plain;
            int count = with_preset ? 4 : 2;
            n = 0;
            stream[n++] = 0;
            for (int k = 0; k < count; ++k) {
                uint8_t body[10];
                uint8_t len = seqn[k] == FW_MSG_PRESET_PULSES ? 6 : 0;
                body[0] = seqn[k];
                body[1] = host_seq++;
                for (uint8_t i = 0; i < len; i += 2) { /* offsets mostly within +-2000 ticks */
                    uint16_t o = rnd_below(8) ? (uint16_t)(rnd_below(4001) - 2000) : (uint16_t)rnd();
                    body[2 + i] = (uint8_t)o;
                    body[3 + i] = (uint8_t)(o >> 8);
                }
                uint16_t crc = ref_crc(body, 2u + len);
                body[2 + len] = (uint8_t)crc;
                body[3 + len] = (uint8_t)(crc >> 8);
                n += fw_cobs_encode(body, 4u + len, stream + n);
                stream[n++] = 0;
            }
        } else if (kind < 7) {
            n = make_frame(stream);
            if (kind >= 3) {
                n = mutate(stream, n);
            }
        } else { /* noise, some zeros */
            n = rnd_below(70);
            for (size_t i = 0; i < n; ++i) {
                stream[i] = rnd_below(8) ? (uint8_t)rnd() : 0;
            }
        }
        if (rnd_below(4) == 0) {
            now += rnd_below(45); /* ms; crosses period ends at random */
            if (rnd_below(2)) {
                fw_advance(&core, now);
            } else { /* as the AVR: updates from the timer, the clock from fw_tick() */
                while ((int32_t)(now - fw_next_update_ms(&core)) >= 0) {
                    fw_period(&core);
                }
                fw_tick(&core, now, (uint16_t)rnd_below(2000));
            }
        }
        /* the background EEPROM writer: a byte per iteration, or a reset in the middle */
        if (bg_len > 0 && rnd_below(40) == 0) {
            fw_boot_t boot = {FW_RESET_EXTERNAL, 1, core.boot_id};
            uint16_t id = core.boot_id;
            bg_len = 0;
            sim.have_last = 0; /* the pulses restart at the centre */
            fw_init(&core, &hal, &boot);
            memset(last_counters, 0, sizeof last_counters); /* a reset zeroes them */
            ref_len = 0; /* and drops a partial frame */
            ref_discard = 0;
            ++mid_save_resets;
            if ((uint16_t)(core.boot_id - id) != 1u && (core.boot_id & 0xFFu) != 0u) {
                fail("warm boot id did not count on", cur_seg);
            }
            if (have_good && (!core.rec_valid ||
                              memcmp(last_good, sim.eeprom + (core.rec_slot ? FW_EEPROM_SLOT_B
                                                                            : FW_EEPROM_SLOT_A),
                                     sizeof last_good) != 0 || !core.cal_from_eeprom)) {
                fail("a save interrupted by a reset lost the previous record", cur_seg);
            }
        } else if (bg_len > 0) {
            sim.eeprom[bg_addr + bg_pos] = bg_buf[bg_pos];
            if (++bg_pos == bg_len) {
                bg_len = 0;
                sim.out_len = 0;
                fw_eeprom_done(&core, 1);
                if (!core.saving && core.rec_valid) {
                    note_saved();
                    ++saves_done;
                }
            }
        }
        bg_async = (int)rnd_below(2);

        /* feed byte by byte, checking at every delimiter */
        for (size_t i = 0; i < n; ++i) {
            uint8_t b = stream[i];
            if (b != 0) {
                fw_rx(&core, &b, 1);
                if (!ref_discard) {
                    if (ref_len < FW_WIRE_MAX - 1u) {
                        ref_buf[ref_len++] = b;
                    } else {
                        ref_len = 0;
                        ref_discard = 1;
                    }
                }
                continue;
            }
            /* a delimiter: one segment */
            ++segments;
            cur_seg = segments;
            uint8_t body[64];
            int m = (!ref_discard && ref_len > 0) ? ref_cobs_decode(ref_buf, ref_len, body) : -1;
            int ok = m >= (int)FW_BODY_MIN && m <= (int)FW_BODY_MAX &&
                     ref_crc(body, (size_t)m - 2) == (uint16_t)(body[m - 2] | (body[m - 1] << 8));
            int bad_len_targets = ok && body[0] == FW_MSG_SET_TARGETS &&
                                  !(m - 4 == 6 || m - 4 == 8 || m - 4 == 14);
            int preset = ok && body[0] == FW_MSG_PRESET_PULSES && m - 4 == 6;
            snap_t before, after;
            uint16_t rec_seq_before = core.rec_seq;
            uint8_t rec_valid_before = core.rec_valid;
            uint8_t version_ok_before = core.version_ok;
            snap(&before);
            sim.out_len = 0;
            sim.bad_reply = 0;
            fw_rx(&core, &b, 1);
            snap(&after);
            if (preset) {
                check_preset(&before, &after, version_ok_before, body + 2, segments);
                presets += !before.enabled && !before.failsafe && version_ok_before;
            } else if (ok && memcmp(before.pulse, after.pulse, sizeof before.pulse) != 0) {
                fail("a frame other than PRESET_PULSES changed a pulse", segments);
            }
            if (core.rec_valid && (!rec_valid_before || core.rec_seq != rec_seq_before) &&
                !core.saving) {
                note_saved(); /* a synchronous save completed */
                ++saves_done;
            }
            if (!ok && ref_len > 0 && !ref_discard) {
                ++invalid;
            } else if (ok) {
                ++valid;
            }
            if (!ok && memcmp(&before, &after, sizeof before) != 0) {
                fail("a rejected frame changed the state", segments);
            }
            if (!ok && sim.out_len) {
                fail("a rejected frame was answered", segments);
            }
            if (bad_len_targets && (before.has_setpoint != after.has_setpoint ||
                                    memcmp(before.sp_offset, after.sp_offset,
                                           sizeof before.sp_offset) != 0 ||
                                    before.sp_t_rx_ms != after.sp_t_rx_ms)) {
                fail("SET_TARGETS of a bad length changed the setpoint", segments);
            }
            if (!preset && (before.has_setpoint != after.has_setpoint ||
                memcmp(before.sp_offset, after.sp_offset, sizeof before.sp_offset) != 0 ||
                memcmp(before.sp_rate_k, after.sp_rate_k, sizeof before.sp_rate_k) != 0 ||
                memcmp(before.sp_rate_r, after.sp_rate_r, sizeof before.sp_rate_r) != 0 ||
                before.sp_t_rx_ms != after.sp_t_rx_ms)) {
                ++accepted_setpoints; /* (only from valid frames, checked above) */
            }
            if (sim.bad_reply) {
                fail("malformed reply", segments);
            }
            uint16_t cnt[4] = {core.crc_errors, core.framing_errors, core.dropped,
                               core.out_of_order};
            for (int k = 0; k < 4; ++k) {
                if (cnt[k] < last_counters[k]) {
                    fail("a counter decreased", segments);
                }
                last_counters[k] = cnt[k];
            }
            ref_len = 0;
            ref_discard = 0;
        }
    }
    printf("fuzz: %ld iterations, %ld segments (%ld valid, %ld rejected), %ld setpoints "
           "accepted, %ld presets accepted, %ld saves, %ld resets mid-save, seed %lu: %s\n",
           iterations, segments, valid, invalid, accepted_setpoints, presets, saves_done,
           mid_save_resets, seed, sim.violations ? "FAILED" : "ok");
    return sim.violations ? 1 : 0;
}
