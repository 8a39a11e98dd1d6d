/*
 * gimbal_fw.cpp - AVR main of the gimbal_vbac servo firmware (Arduino Micro, ATmega32U4).
 *
 * Hardware glue around fw_core (the protocol/state machine, portable C):
 *   - Timer1 fast PWM, mode 14 (TOP = ICR1), prescaler 8: 0.5 us ticks, 20 ms period. The
 *     three servo pulses come straight from OC1A/OC1B/OC1C = PB5/PB6/PB7 = D9/D10/D11, so
 *     serial traffic and interrupts cannot add jitter. OCR1x are double-buffered (loaded at
 *     BOTTOM in fast PWM), so a new pulse width always applies to a whole pulse.
 *   - The Timer1 overflow interrupt runs one servo period of the core (failsafe check + one
 *     slew step) and writes the OCRs (unless the main loop is inside the core just then; it
 *     then runs that period itself on leaving). Only period updates write the OCRs.
 *   - The main loop moves bytes between the link and the core and never blocks: a reply goes
 *     out only when the link has room for the whole frame; until then it waits in a small
 *     queue, where newer replies push out the oldest.
 *   - Hardware watchdog 250 ms, petted by the main loop only.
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

/* ---- Timer1 servo PWM ---------------------------------------------------------------------- */

/* Fast PWM period is TOP + 1 timer clocks: 40000 ticks of 0.5 us = 20 ms. */
static const uint16_t TIMER1_TOP = 39999u;
/* Output enable/disable only while every output is low: after the longest pulse the core can
 * command (5200 ticks = 2.6 ms) and well before TOP (the next pulse starts at BOTTOM). */
static const uint16_t SAFE_SWITCH_FROM = 5400u; /* ticks after BOTTOM */
static const uint16_t SAFE_SWITCH_TO = TIMER1_TOP - 400u;
static const uint8_t COM_BITS = (1 << COM1A1) | (1 << COM1B1) | (1 << COM1C1); /* non-inverting */
static const uint8_t SERVO_PINS = (1 << PB5) | (1 << PB6) | (1 << PB7);

static fw_core_t core;
static volatile uint8_t outputs_wanted; /* set by the core (maybe from the ISR) */
static uint8_t outputs_applied;

static void timer1_setup(void)
{
    TIMSK1 = 0;
    TCCR1B = 0; /* stop while configuring (the Arduino core's init() set it up for analogWrite) */
    TCCR1A = (1 << WGM11); /* mode 14 = WGM13:0 1110, outputs disconnected */
    ICR1 = TIMER1_TOP;
    TCNT1 = 0;
    PORTB &= (uint8_t)~SERVO_PINS; /* disconnected outputs drive low: no pulses, servos limp */
    DDRB |= SERVO_PINS;
    TIFR1 = (1 << TOV1);
    TIMSK1 = (1 << TOIE1);
    TCCR1B = (1 << WGM13) | (1 << WGM12) | (1 << CS11); /* prescaler 8: 16 MHz / 8 = 2 MHz */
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
    if (tcnt >= SAFE_SWITCH_FROM && tcnt <= SAFE_SWITCH_TO) {
        if (want) {
            TCCR1A |= COM_BITS;
        } else {
            TCCR1A &= (uint8_t)~COM_BITS;
        }
        outputs_applied = want;
    }
    SREG = sreg;
}

/* Set while the main loop is inside the core (fw_core is not reentrant). A period that ends
 * meanwhile is left to the main loop, which runs it as soon as it leaves the core (within
 * about a millisecond, long before the next TOP), instead of masking TOIE1: a masked TOV1
 * would be kept pending by the real chip but is lost by simavr 1.6. */
static volatile uint8_t in_core;
static volatile uint8_t period_pending;

ISR(TIMER1_OVF_vect)
{
    /* Runs at TOP, once per 20 ms: one slew step. In fast PWM the OCR1x buffers are loaded at
     * BOTTOM, one tick after TOP and before this code gets to write them, so what is written
     * here shapes the next pulse, as a whole. */
    if (in_core) {
        period_pending = 1;
        return;
    }
    fw_period(&core);
}

static void core_enter(void) { in_core = 1; }

static void core_leave(void)
{
    for (;;) {
        cli();
        if (!period_pending) {
            in_core = 0;
            sei();
            return;
        }
        period_pending = 0;
        sei();
        fw_period(&core); /* still marked in_core: the ISR cannot run one concurrently */
    }
}

/* ---- HAL for the core ---------------------------------------------------------------------- */

static int hal_eeprom_read(void *, uint16_t addr, uint8_t *buf, uint16_t n)
{
    eeprom_read_block(buf, (const void *)(uintptr_t)addr, n);
    return 0;
}

static int hal_eeprom_write(void *, uint16_t addr, const uint8_t *buf, uint16_t n)
{
    /* ~3.4 ms per changed byte, up to ~120 ms for the record: pet the watchdog first. Servo
     * periods ending meanwhile are merged into one (see in_core): the pulses hold their
     * widths for that time and the core's clock falls behind by as much. */
    wdt_reset();
    eeprom_update_block(buf, (void *)(uintptr_t)addr, n);
    wdt_reset();
    return 0;
}

static void hal_outputs(void *, int enabled) { outputs_wanted = enabled ? 1 : 0; }

static void hal_pulses(void *, const uint16_t pulse[FW_SERVO_COUNT])
{
    /* Fast PWM: the output is high from BOTTOM through the compare match, OCR + 1 ticks. */
    OCR1A = pulse[0] - 1u;
    OCR1B = pulse[1] - 1u;
    OCR1C = pulse[2] - 1u;
}

/* ---- transmit queue: whole frames, dropped when full, never waited for -------------------- */

static uint8_t txq[96]; /* two of the largest frames (46 bytes) */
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

/* Send queued frames that fit completely into the link's free space; what does not fit waits
 * for a later loop (or is pushed out by newer replies, see hal_tx). */
static void tx_flush(void)
{
    while (txq_len > 0) {
        uint8_t n = txq_first_len();
        if (link_space() < n) {
            break;
        }
        link_write(txq, n);
        txq_pop(n);
    }
}

/* ---- main loop ------------------------------------------------------------------------------- */

/* Record and clear the reset cause before anything else: after a watchdog reset the watchdog
 * stays enabled at its shortest timeout (16 ms) and would reset us again during setup. */
uint8_t reset_cause __attribute__((section(".noinit")));
extern "C" void early_wdt_off(void) __attribute__((naked, used, section(".init3")));
extern "C" void early_wdt_off(void)
{
    reset_cause = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

static void led_update(void)
{
    uint8_t on;
    if ((reset_cause & (1 << WDRF)) && core.next_period_ms < 1000u) {
        on = (uint8_t)((core.next_period_ms / 50u) & 1u); /* 10 Hz for 1 s: watchdog reset */
    } else if (core.failsafe) {
        on = (uint8_t)((core.next_period_ms / 100u) & 1u); /* 5 Hz */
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
    fw_init(&core, &hal); /* disabled, centre pulses (or the EEPROM calibration) */
    timer1_setup();
    link_begin();
    sei();
    wdt_enable(WDTO_250MS);
}

static void fw_loop(void)
{
    uint8_t buf[32];
#ifdef GIMBAL_TEST_HANG_MS
    /* Test build only (make uart-hangtest): hang the main loop to prove the watchdog. */
    if (core.now_ms >= GIMBAL_TEST_HANG_MS) {
        for (;;) {
        }
    }
#endif
    if (!link_bootloader_requested()) {
        wdt_reset();
    }
    uint8_t n = link_read(buf, sizeof buf);

    core_enter();
    uint8_t sreg = SREG;
    cli();
    uint16_t tcnt = TCNT1; /* 16-bit read through TEMP: not interruptible */
    SREG = sreg;
    /* ms since reset: the last period end the core has run plus the time into this period
     * (2000 ticks of 0.5 us per ms). Right after a TOP not yet run this is a little behind;
     * fw_advance() ignores that, the clock never goes backwards. */
    uint32_t now = core.next_period_ms - FW_PERIOD_MS + tcnt / 2000u;
    fw_advance(&core, now);
    if (n) {
        fw_rx(&core, buf, n);
    }
    core_leave();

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
