/*
 * gimbal_fw.cpp - AVR main of the gimbal_vbac servo firmware (Arduino Micro, ATmega32U4).
 *
 * Hardware glue around fw_core (the protocol/state machine, portable C):
 *   - Timer1 fast PWM, mode 14 (TOP = ICR1), prescaler 8: 0.5 us ticks, a servo frame period
 *     of 3..20 ms (SET_FRAME_PERIOD). The three servo pulses come straight from
 *     OC1A/OC1B/OC1C = PB5/PB6/PB7 = D9/D10/D11, so serial traffic and interrupts cannot add
 *     jitter. OCR1x are double-buffered (loaded at BOTTOM in fast PWM), so a new pulse width
 *     always applies to a whole pulse.
 *   - The period update (failsafe check + one slew step, fw_period) runs from a Timer3 compare
 *     interrupt 1 ms (2000 ticks) before Timer1's BOTTOM, so what it writes to OCR1x shapes
 *     the very next pulse: a setpoint received up to 1 ms before a period start is in that
 *     period's pulse. (At TOP, as before, the buffers load one tick later, before the code
 *     can write them: the pulse after next.) Timer3 shares Timer1's prescaler; the Timer1
 *     overflow interrupt (at TOP, just before BOTTOM) re-aligns it every period
 *     (TCNT3 = TCNT1), applies a new period length (ICR1) and advances the millisecond time
 *     base, so the firmware clock is the hardware's and never loses a period.
 *   - While the main loop is inside the core the period interrupt only counts the period;
 *     the main loop runs every counted period as it leaves the core. The main loop enters the
 *     core for one received frame at a time (and to finish an EEPROM save), so a counted
 *     period still runs long before BOTTOM.
 *   - The main loop moves bytes between the link and the core and never blocks: a reply goes
 *     out only when the link has room for the whole frame plus one byte (a write that fills
 *     the USB endpoint bank exactly makes the core's USB_Send wait for a zero-length packet,
 *     up to 250 ms); until then it waits in a small queue, where newer replies push out the
 *     oldest. EEPROM saves are written one byte per loop pass while the EEPROM is ready
 *     (3.4 ms per byte), never waited for.
 *   - Hardware watchdog in interrupt-and-reset mode, 125 ms + 125 ms, petted by the main loop
 *     only: the first timeout's interrupt leaves a marker in .noinit RAM (Caterina clears
 *     MCUSR, so WDRF alone cannot tell a watchdog reset), the second resets.
 *   - Boot identity: a .noinit record (magic, boot id, marker, check byte) survives resets
 *     but not power loss; with MCUSR (when no bootloader cleared it), the marker and the
 *     USB controller's state it gives the reset cause and tells a warm from a cold boot
 *     (fw_boot_t). Caterina's own RAM (from 0x100, its stack at the top, the boot key at
 *     0x800) lies outside it; tests/test_firmware.py checks the address.
 *   - EEPROM through avr-libc.
 *
 * Two link variants:
 *   default         USB CDC through the Arduino core's Serial (the real board)
 *   GIMBAL_UART     hardware USART1 (RX = PD2 = D0, TX = PD3 = D1) at 115200 baud, for
 *                   simavr, which cannot emulate the 32U4's USB. Own main(), no Arduino core.
 *
 * Status LED on D13 (PC7): off = disabled, on = enabled, blinking 5 Hz = failsafe latched,
 * flickering 10 Hz for the first second after a watchdog reset.
 */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <string.h>

#include "fw_core.h"

#ifndef GIMBAL_UART
#include <Arduino.h>
#endif

/* ---- Timer1 servo PWM, Timer3 period interrupt ----------------------------------------------- */

static const uint16_t TICKS_PER_MS = 2000u; /* 16 MHz / 8 */
/* The period update runs this long before BOTTOM (FW_LEAD_MS), i.e. at TCNT3 = TOP - 2000. */
static const uint16_t LEAD_TICKS = (uint16_t)(FW_LEAD_MS * 2000u);
/* Output enable/disable only while every output is low: after the longest pulse the caps
 * allow (plus 100 us) and 100 us before TOP (the next pulse starts at BOTTOM). */
static const uint16_t SAFE_SWITCH_FROM = (uint16_t)(2u * (GIMBAL_MAX_PULSE_US + 100u));
static const uint16_t SAFE_SWITCH_BEFORE_TOP = 200u;
static const uint8_t COM_BITS = (1 << COM1A1) | (1 << COM1B1) | (1 << COM1C1); /* non-inverting */
static const uint8_t SERVO_PINS = (1 << PB5) | (1 << PB6) | (1 << PB7);

static fw_core_t core;
static volatile uint8_t outputs_wanted; /* set by the core (maybe from the ISR) */
static uint8_t outputs_applied;

/* Hardware time base: ms at the BOTTOM that started the current Timer1 period, and that
 * period's length. Written only by the Timer1 overflow interrupt. */
static volatile uint32_t hw_base_ms;
static volatile uint8_t hw_period_ms = FW_PERIOD_DEFAULT_MS;
/* Period (ms) of the pulse computed last: the TOP that the next BOTTOM must load. */
static volatile uint8_t next_period_ms = FW_PERIOD_DEFAULT_MS;

static uint16_t top_for(uint8_t period_ms) { return (uint16_t)(period_ms * TICKS_PER_MS - 1u); }

/* Firmware clock from the hardware: ms and ticks into that ms. */
static void hw_clock(uint32_t *ms, uint16_t *frac)
{
    uint8_t sreg = SREG;
    cli();
    uint32_t base = hw_base_ms;
    uint16_t tcnt = TCNT1; /* 16-bit read through TEMP: not interruptible */
    if ((TIFR1 & (1 << TOV1)) && tcnt < TICKS_PER_MS) {
        base += hw_period_ms; /* wrapped, the overflow interrupt has not run yet */
    }
    SREG = sreg;
    *ms = base + tcnt / TICKS_PER_MS;
    *frac = (uint16_t)(tcnt % TICKS_PER_MS);
}

static void timer_setup(void)
{
    TIMSK1 = 0;
    TIMSK3 = 0;
    GTCCR = (1 << TSM) | (1 << PSRSYNC); /* hold the shared prescaler: start both together */
    TCCR1B = 0; /* stop while configuring (the Arduino core's init() set both up for analogWrite) */
    TCCR3B = 0;
    TCCR1A = (1 << WGM11); /* mode 14 = WGM13:0 1110, outputs disconnected */
    TCCR3A = 0;            /* Timer3 normal mode, no output: only its compare A interrupt */
    hw_period_ms = next_period_ms;
    ICR1 = top_for(hw_period_ms);
    OCR3A = (uint16_t)(top_for(hw_period_ms) - LEAD_TICKS);
    TCNT1 = 0;
    TCNT3 = 0;
    PORTB &= (uint8_t)~SERVO_PINS; /* disconnected outputs drive low: no pulses, servos limp */
    DDRB |= SERVO_PINS;
    TIFR1 = (1 << TOV1);
    TIFR3 = (1 << OCF3A);
    TIMSK1 = (1 << TOIE1);
    TIMSK3 = (1 << OCIE3A);
    TCCR1B = (1 << WGM13) | (1 << WGM12) | (1 << CS11); /* prescaler 8: 16 MHz / 8 = 2 MHz */
    TCCR3B = (1 << CS31);
    GTCCR = 0; /* go: firmware time 0 is this BOTTOM */
}

/* Attach/detach the compare outputs, but only inside the safe window, so no pulse is ever cut
 * short (a truncated pulse would be a jump command to the servo). */
static void apply_outputs(void)
{
    uint8_t want = outputs_wanted;
    if (want == outputs_applied) {
        return;
    }
    uint8_t sreg = SREG;
    cli();
    uint16_t tcnt = TCNT1; /* 16-bit access through TEMP: not interruptible */
    uint16_t top = ICR1;
    if (tcnt >= SAFE_SWITCH_FROM && tcnt + SAFE_SWITCH_BEFORE_TOP <= top) {
        if (want) {
            TCCR1A |= COM_BITS;
        } else {
            TCCR1A &= (uint8_t)~COM_BITS;
        }
        outputs_applied = want;
    }
    SREG = sreg;
}

ISR(TIMER1_OVF_vect)
{
    /* At TOP: BOTTOM follows one tick later (wait for it, at most 8 cycles, so that a shorter
     * new TOP is never below the count). Then: the time base moves on by the period that
     * ended, the new period's TOP is loaded, and Timer3 is re-aligned so that its compare
     * match comes LEAD_TICKS before the next BOTTOM. */
    uint16_t old_top = ICR1;
    while (TCNT1 == old_top) {
    }
    hw_base_ms += hw_period_ms;
    uint8_t period = next_period_ms;
    uint16_t top = top_for(period);
    if (period != hw_period_ms) {
        ICR1 = top;
        hw_period_ms = period;
    }
    OCR3A = (uint16_t)(top - LEAD_TICKS);
    TCNT3 = TCNT1; /* same prescaler: within one tick from here on */
}

/* Set while the main loop is inside the core (fw_core is not reentrant). A period that falls
 * due meanwhile is counted and run by the main loop as it leaves the core, instead of masking
 * the interrupt (simavr 1.6 also drops an interrupt that becomes pending while masked). */
static volatile uint8_t in_core;
static volatile uint8_t periods_pending;

/* One period update; counts it as late if its pulse has already started (the OCR1x it wrote
 * then shape the pulse after). */
static void run_period(void)
{
    fw_period(&core);
    uint32_t ms;
    uint16_t frac;
    hw_clock(&ms, &frac);
    if ((int32_t)(ms - core.last_start_ms) >= 0 && core.late_periods != 0xFFFFu) {
        ++core.late_periods;
    }
}

ISR(TIMER3_COMPA_vect)
{
    if (in_core) {
        ++periods_pending;
        return;
    }
    run_period();
}

static void core_enter(void) { in_core = 1; }

static void core_leave(void)
{
    for (;;) {
        cli();
        if (!periods_pending) {
            in_core = 0;
            sei();
            return;
        }
        --periods_pending;
        sei();
        run_period(); /* still marked in_core: the ISR cannot run one concurrently */
    }
}

/* ---- EEPROM: synchronous at start-up, one byte per main loop pass afterwards ----------------- */

static uint8_t ee_sync = 1; /* fw_init (boot counter, nothing else runs yet) */
static uint8_t ee_buf[FW_EEPROM_RECORD_LEN];
static uint16_t ee_addr;
static uint8_t ee_len, ee_pos;

static int hal_eeprom_read(void *, uint16_t addr, uint8_t *buf, uint16_t n)
{
    eeprom_read_block(buf, (const void *)(uintptr_t)addr, n);
    return 0;
}

static int hal_eeprom_write(void *, uint16_t addr, const uint8_t *buf, uint16_t n)
{
    if (ee_sync) {
        eeprom_update_block(buf, (void *)(uintptr_t)addr, n); /* a byte or two at start-up */
        return 0;
    }
    if (ee_len || n > sizeof ee_buf) {
        return -1;
    }
    memcpy(ee_buf, buf, n);
    ee_addr = addr;
    ee_pos = 0;
    ee_len = (uint8_t)n;
    return 1;
}

/* Main loop: write the next changed byte of a save when the EEPROM is ready (3.4 ms per
 * byte); after the last one the core verifies and answers. Nothing waits: the servo periods,
 * the link and the watchdog carry on throughout (SAVE_CALIBRATION used to stop the periods
 * for ~126 ms). */
static void eeprom_step(void)
{
    if (!ee_len || !eeprom_is_ready()) {
        return;
    }
    while (ee_pos < ee_len) {
        uint8_t *a = (uint8_t *)(uintptr_t)(ee_addr + ee_pos);
        uint8_t v = ee_buf[ee_pos++];
        if (eeprom_read_byte(a) != v) {
            eeprom_write_byte(a, v); /* starts the write; the EEPROM is busy for 3.4 ms */
            return;
        }
    }
    ee_len = 0;
    core_enter();
    fw_eeprom_done(&core, 1);
    core_leave();
}

static void hal_outputs(void *, int enabled) { outputs_wanted = enabled ? 1 : 0; }

static void hal_pulses(void *, const uint16_t pulse[FW_SERVO_COUNT], uint8_t period_ms)
{
    /* Fast PWM: the output is high from BOTTOM through the compare match, OCR + 1 ticks. The
     * 16-bit writes share Timer1's TEMP register with the overflow interrupt: not
     * interruptible (this may run from the main loop: see core_leave, and PRESET_PULSES,
     * which loads its widths at once so that an ENABLE right after it outputs them). */
    uint8_t sreg = SREG;
    cli();
    OCR1A = pulse[0] - 1u;
    OCR1B = pulse[1] - 1u;
    OCR1C = pulse[2] - 1u;
    next_period_ms = period_ms;
    SREG = sreg;
}

/* ---- transmit queue: whole frames, dropped when full, never waited for -------------------- */

static uint8_t txq[2 * FW_WIRE_MAX]; /* two of the largest frames (54 bytes) */
static uint8_t txq_len;
static uint16_t tx_dropped; /* frames not sent for lack of room (diagnostics only) */

/* Length of the first queued frame, including its 0x00 delimiter. */
static uint8_t txq_first_len(void)
{
    uint8_t n = 0;
    while (n < txq_len && txq[n] != 0) {
        ++n;
    }
    return (uint8_t)(n + 1);
}

static void txq_pop(uint8_t n)
{
    txq_len = (uint8_t)(txq_len - n);
    memmove(txq, txq + n, txq_len);
}

static void hal_tx(void *, const uint8_t *wire, uint16_t n)
{
    if (n > sizeof txq) {
        return;
    }
    /* Host not reading: drop the oldest replies, the newest state is worth more. */
    while (txq_len + n > sizeof txq) {
        txq_pop(txq_first_len());
        ++tx_dropped;
    }
    memcpy(txq + txq_len, wire, n);
    txq_len = (uint8_t)(txq_len + n);
}

static const fw_hal_t hal = {NULL, hal_eeprom_read, hal_eeprom_write, hal_outputs, hal_pulses,
                             hal_tx};

/* ---- link ------------------------------------------------------------------------------------ */

#ifdef GIMBAL_UART

/* USART1, interrupt driven, 115200 baud: UBRR = 16 MHz / (8 * 115200) - 1 = 16 with U2X
 * (117.6 kbaud, +2.1 %, the usual Arduino setting). */
static volatile uint8_t rxr[64], rxr_head, rxr_tail;
static volatile uint8_t txr[128], txr_head, txr_tail;

ISR(USART1_RX_vect)
{
    uint8_t b = UDR1;
    uint8_t next = (uint8_t)((rxr_head + 1) % sizeof rxr);
    if (next != rxr_tail) { /* full: the byte is lost, the CRC/COBS check catches it */
        rxr[rxr_head] = b;
        rxr_head = next;
    }
}

ISR(USART1_UDRE_vect)
{
    if (txr_tail == txr_head) {
        UCSR1B &= (uint8_t)~(1 << UDRIE1);
        return;
    }
    UDR1 = txr[txr_tail];
    txr_tail = (uint8_t)((txr_tail + 1) % sizeof txr);
}

static void link_begin(void)
{
    UBRR1 = 16;
    UCSR1A = (1 << U2X1);
    UCSR1C = (1 << UCSZ11) | (1 << UCSZ10); /* 8N1 */
    UCSR1B = (1 << RXEN1) | (1 << TXEN1) | (1 << RXCIE1);
}

static uint8_t link_read(uint8_t *buf, uint8_t max)
{
    uint8_t n = 0;
    while (n < max && rxr_tail != rxr_head) {
        buf[n++] = rxr[rxr_tail];
        rxr_tail = (uint8_t)((rxr_tail + 1) % sizeof rxr);
    }
    return n;
}

static uint8_t link_space(void)
{
    return (uint8_t)((txr_tail - txr_head - 1 + sizeof txr) % sizeof txr);
}

static void link_write(const uint8_t *buf, uint8_t n)
{
    while (n--) {
        txr[txr_head] = *buf++;
        txr_head = (uint8_t)((txr_head + 1) % sizeof txr);
    }
    UCSR1B |= (1 << UDRIE1);
}

static uint8_t link_bootloader_requested(void) { return 0; }

#else /* USB CDC */

static void link_begin(void) { Serial.begin(115200); /* baud rate ignored by USB CDC */ }

static uint8_t link_read(uint8_t *buf, uint8_t max)
{
    uint8_t n = 0;
    while (n < max && Serial.available() > 0) {
        buf[n++] = (uint8_t)Serial.read();
    }
    return n;
}

static uint8_t link_space(void)
{
    /* Free bytes in the CDC IN endpoint; 0 when the host is not reading. Writing no more than
     * this never makes USB_Send wait (it can wait 250 ms on a full endpoint). */
    int n = Serial.availableForWrite();
    return n > 0 ? (uint8_t)n : 0;
}

static void link_write(const uint8_t *buf, uint8_t n) { Serial.write(buf, n); }

/* The 1200-baud touch (port opened at 1200 baud, DTR dropped) makes the CDC code arm a 120 ms
 * watchdog reset into the Caterina bootloader; we must then stop petting the watchdog. */
static uint8_t link_bootloader_requested(void) { return Serial.baud() == 1200 && !Serial.dtr(); }

#endif

/* Send queued frames that fit into the link's free space with a byte to spare; what does not
 * fit waits for a later loop (or is pushed out by newer replies, see hal_tx). Never filling
 * the CDC endpoint bank exactly keeps USB_Send from waiting for a zero-length packet. */
static void tx_flush(void)
{
    while (txq_len > 0) {
        uint8_t n = txq_first_len();
        if (link_space() <= n) {
            break;
        }
        link_write(txq, n);
        txq_pop(n);
    }
}

/* ---- boot identity and reset cause ------------------------------------------------------------ */

/* Kept across resets in .noinit RAM (not cleared by the C start-up); invalid after power loss,
 * when RAM holds noise. `check` ties the fields together. */
enum { MARK_NONE = 0, MARK_WATCHDOG = 1, MARK_UPLOAD = 2 };
static const uint16_t BOOT_MAGIC = 0xB007u;
struct boot_mark_t {
    uint16_t magic;
    uint16_t boot_id;
    uint8_t marker;
    uint8_t check;
};
static volatile boot_mark_t boot_mark __attribute__((section(".noinit")));

static uint8_t mark_check(uint16_t boot_id, uint8_t marker)
{
    return (uint8_t)(0x5Au ^ (uint8_t)boot_id ^ (uint8_t)(boot_id >> 8) ^ marker);
}

static void set_marker(uint8_t marker)
{
    boot_mark.marker = marker;
    boot_mark.check = mark_check(boot_mark.boot_id, marker);
}

/* Read before anything else: MCUSR (0 when Caterina ran first: it clears it), and whether the
 * USB controller is already on (Caterina's 8 s session ran USB_Init before starting us; after
 * a power-on or watchdog reset it jumps to the sketch before touching USB). After a watchdog
 * reset the watchdog stays enabled at its shortest timeout (16 ms) and would reset us again
 * during setup: off. */
static uint8_t mcusr_at_boot __attribute__((section(".noinit")));
static uint8_t usb_was_on __attribute__((section(".noinit")));
extern "C" void early_boot(void) __attribute__((naked, used, section(".init3")));
extern "C" void early_boot(void)
{
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
#ifdef USBCON
    usb_was_on = (USBCON & (1 << USBE)) ? 1 : 0;
#else
    usb_was_on = 0;
#endif
}

static fw_boot_t boot_info(void)
{
    fw_boot_t b;
    uint8_t valid = boot_mark.magic == BOOT_MAGIC &&
                    boot_mark.check == mark_check(boot_mark.boot_id, boot_mark.marker);
    uint8_t marker = valid ? boot_mark.marker : (uint8_t)MARK_NONE;
    b.warm = valid;
    b.prev_boot_id = valid ? boot_mark.boot_id : 0u;
    if (marker == MARK_UPLOAD) {
        b.cause = FW_RESET_UPLOAD;
    } else if (mcusr_at_boot & (1 << WDRF)) {
        b.cause = FW_RESET_WATCHDOG;
    } else if (mcusr_at_boot & (1 << BORF)) {
        b.cause = (mcusr_at_boot & (1 << PORF)) ? FW_RESET_POWER_ON : FW_RESET_BROWN_OUT;
    } else if (mcusr_at_boot & (1 << EXTRF)) {
        b.cause = FW_RESET_EXTERNAL;
    } else if (mcusr_at_boot & (1 << PORF)) {
        b.cause = FW_RESET_POWER_ON;
    } else if (marker == MARK_WATCHDOG) {
        b.cause = FW_RESET_WATCHDOG; /* MCUSR cleared by the bootloader: the marker tells */
    } else if (!valid) {
        b.cause = FW_RESET_POWER_ON; /* RAM was lost */
    } else if (usb_was_on) {
        b.cause = FW_RESET_BOOTLOADER; /* reset button or brown-out, through Caterina's 8 s */
    } else {
        b.cause = FW_RESET_UNKNOWN;
    }
    return b;
}

/* ---- watchdog: interrupt first (the marker), reset at the second timeout ---------------------- */

/* WDTCSR: interrupt and system reset mode, WDP = 3 (16K cycles of the 128 kHz oscillator:
 * 125 ms). The change needs WDCE|WDE then the value within four cycles: asm, as avr-libc's
 * wdt_enable() (which cannot set WDIE). */
static void wdt_arm(void)
{
    uint8_t value = (uint8_t)((1 << WDIE) | (1 << WDE) | (1 << WDP1) | (1 << WDP0));
    __asm__ __volatile__("in __tmp_reg__,__SREG__\n\t"
                         "cli\n\t"
                         "wdr\n\t"
                         "sts %0, %1\n\t"
                         "sts %0, %2\n\t"
                         "out __SREG__,__tmp_reg__\n\t"
                         :
                         : "n"(_SFR_MEM_ADDR(WDTCSR)), "r"((uint8_t)((1 << WDCE) | (1 << WDE))),
                           "r"(value)
                         : "r0");
}

ISR(WDT_vect)
{
    /* The main loop has not petted the watchdog for 125 ms. The hardware has cleared WDIE: the
     * next timeout resets. Leave the reason where the next boot finds it. */
    set_marker(MARK_WATCHDOG);
}

static uint16_t wdt_near_misses; /* the loop came back between interrupt and reset */

static void wdt_service(uint8_t bootloader_requested)
{
    if (bootloader_requested) {
        /* The 1200-baud touch: the core has armed a 120 ms reset into Caterina; let it come. */
        if (boot_mark.marker != MARK_UPLOAD) {
            set_marker(MARK_UPLOAD);
        }
        return;
    }
    if (boot_mark.marker != MARK_NONE) {
        /* the watchdog interrupt ran but the loop is back (or a touch was cancelled and the
         * core restored WDTCSR): clear the marker and re-arm the interrupt stage */
        set_marker(MARK_NONE);
        if (wdt_near_misses != 0xFFFFu) {
            ++wdt_near_misses;
        }
        wdt_arm();
        return;
    }
    wdt_reset();
}

/* ---- main loop ------------------------------------------------------------------------------- */

static void led_update(void)
{
    uint32_t ms;
    uint16_t frac;
    hw_clock(&ms, &frac); /* read under cli: 32 bits are not atomic */
    uint8_t on;
    if (core.reset_cause == FW_RESET_WATCHDOG && ms < 1000u) {
        on = (uint8_t)((ms / 50u) & 1u); /* 10 Hz for 1 s: watchdog reset */
    } else if (core.failsafe) {
        on = (uint8_t)((ms / 100u) & 1u); /* 5 Hz */
    } else {
        on = core.enabled;
    }
    if (on) {
        PORTC |= (1 << PC7);
    } else {
        PORTC &= (uint8_t)~(1 << PC7);
    }
}

static void fw_setup(void)
{
    DDRC |= (1 << PC7); /* D13 status LED */
    fw_boot_t boot = boot_info();
    fw_init(&core, &hal, &boot); /* disabled, centre pulses (or the EEPROM calibration) */
    ee_sync = 0;
    boot_mark.magic = BOOT_MAGIC;
    boot_mark.boot_id = core.boot_id;
    set_marker(MARK_NONE);
    timer_setup();
    link_begin();
    sei();
    wdt_arm();
}

/* Feed received bytes to the core one frame at a time, so that the core is left (and counted
 * periods run) after every frame: the main loop is never inside the core for long. */
static void feed(const uint8_t *buf, uint8_t n)
{
    while (n) {
        uint8_t k = 0;
        while (k < n && buf[k++] != 0) {
        }
        uint32_t ms;
        uint16_t frac;
        core_enter();
        hw_clock(&ms, &frac);
        fw_tick(&core, ms, frac);
        fw_rx(&core, buf, k);
        core_leave();
        buf += k;
        n = (uint8_t)(n - k);
    }
}

static void fw_loop(void)
{
    uint8_t buf[32];
#ifdef GIMBAL_TEST_HANG_MS
    /* Test build only (make uart-hangtest): hang the main loop to prove the watchdog. */
    uint32_t ms;
    uint16_t frac;
    hw_clock(&ms, &frac);
    if (ms >= GIMBAL_TEST_HANG_MS) {
        for (;;) {
        }
    }
#endif
    wdt_service(link_bootloader_requested());
    uint8_t n = link_read(buf, sizeof buf);
    if (n) {
        feed(buf, n);
    }
    eeprom_step();
    tx_flush();
    apply_outputs();
    led_update();
}

#ifdef GIMBAL_UART
int main(void)
{
    fw_setup();
    for (;;) {
        fw_loop();
    }
}
#else
void setup(void) { fw_setup(); }
void loop(void) { fw_loop(); }
#endif
