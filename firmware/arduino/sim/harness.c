/*
 * harness.c - run the UART build of the servo firmware in simavr, behind a pty.
 *
 *   build/harness [-m MCU] [-s SPEED] build/gimbal_fw_uart.elf
 *
 * - MCU defaults to atmega32u4 (simavr 1.6 has it; it cannot emulate its USB, hence the
 *   USART1 build variant). F_CPU 16 MHz.
 * - The firmware's USART1 is attached to a pty with simavr's uart_pty part. The first line on
 *   stdout is "pty /dev/pts/N": open that with pyserial (uart_pty also points
 *   /tmp/simavr-uart1 at it, but that link is shared by every running harness).
 * - Runs in real time (SPEED 1.0; 0 = as fast as possible), so host timeouts and the
 *   firmware's failsafe timing mean the same as on the board.
 * - Measures the servo pulses on the timer output pins PB5/PB6/PB7 (OC1A/B/C = D9/D10/D11)
 *   through simavr's port pin IRQs and prints, whenever a pulse width changes,
 *       pulse CH WIDTH_CYCLES PERIOD_CYCLES T_MS
 *   (CH 0..2, widths and periods in CPU cycles of 62.5 ns: 8 cycles = one 0.5 us tick,
 *   T_MS = simulated time of the falling edge) and "pulse CH off T_MS LAST_RISE_MS" when a
 *   pin has had no rising edge for 25 ms (outputs released; LAST_RISE_MS: start of the last
 *   pulse).
 * - Prints "reset T_MS" when the firmware restarts (watchdog), "exit STATE" when simavr stops.
 */
#define _GNU_SOURCE
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_timer.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"
#include "uart_pty.h"

#define F_CPU_HZ 16000000u
#define CYCLES_PER_MS (F_CPU_HZ / 1000u)
#define PULSE_OFF_CYCLES (25u * CYCLES_PER_MS) /* > one 20 ms period without a pulse */

typedef struct {
    int ch;
    int high;
    avr_cycle_count_t rise;      /* cycle of the last rising edge */
    avr_cycle_count_t prev_rise; /* the one before, for the period */
    avr_cycle_count_t last_width;
    int off_reported;
    int seen;
} pin_t;

static avr_t *avr;
static pin_t pins[3];
static uart_pty_t pty;
static volatile sig_atomic_t stop;

static double t_ms(avr_cycle_count_t cycle) { return (double)cycle / CYCLES_PER_MS; }

static void pin_changed(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    pin_t *p = param;
    avr_cycle_count_t now = avr->cycle;
    if (value && !p->high) {
        p->prev_rise = p->rise;
        p->rise = now;
        p->high = 1;
        p->off_reported = 0;
    } else if (!value && p->high) {
        p->high = 0;
        avr_cycle_count_t width = now - p->rise;
        avr_cycle_count_t period = p->seen ? p->rise - p->prev_rise : 0;
        /* simavr places edges to within an instruction (1..4 cycles): report changes above
         * that, i.e. every real change of at least one 0.5 us tick (8 cycles). */
        avr_cycle_count_t diff = width > p->last_width ? width - p->last_width : p->last_width - width;
        if (!p->seen || diff > 4) {
            printf("pulse %d %llu %llu %.3f\n", p->ch, (unsigned long long)width,
                   (unsigned long long)period, t_ms(now));
            p->last_width = width;
        }
        p->seen = 1;
    }
}

static void check_pins_off(void)
{
    for (int i = 0; i < 3; ++i) {
        pin_t *p = &pins[i];
        if (p->seen && !p->off_reported && !p->high && avr->cycle - p->rise > PULSE_OFF_CYCLES) {
            printf("pulse %d off %.3f %.3f\n", p->ch, t_ms(avr->cycle), t_ms(p->rise));
            p->off_reported = 1;
            p->seen = 0; /* the next pulse after release is reported again */
        }
    }
}

/*
 * simavr 1.6 fixes for Timer1 (kept here so the firmware stays honest AVR code):
 *
 * 1. In its PWM modes an OCR1x write does not reach the comparator: the compare time
 *    (comp_cycles) is only computed when the timer is (re)configured, so the pin would keep
 *    the pulse width that was in force at TCCR1B time. We hook the OCR1xL writes (the low
 *    byte is written last and triggers the 16-bit update) and update comp_cycles; simavr
 *    schedules the comparators from comp_cycles at each overflow, so the new width applies
 *    from the next period on, like the chip's double-buffered OCR1x.
 * 2. Its ATmega32U4 model has no third comparator (OC1C on PB7). We describe it: OCR1C at
 *    0x8C/0x8D, COM1C1:0 = TCCR1A (0x80) bits 3:2, output on PORTB (0x25) bit 7, as in the
 *    ATmega32U4 datasheet; the interrupt vector is left out (the firmware does not use it).
 */
typedef struct {
    avr_timer_comp_t *comp;
    avr_io_write_t orig;
    void *orig_param;
} ocr_hook_t;
static ocr_hook_t ocr_hooks[AVR_TIMER_COMP_COUNT];

static void ocr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    ocr_hook_t *h = param;
    if (h->orig) {
        h->orig(a, addr, v, h->orig_param);
    } else {
        a->data[addr] = v;
    }
    avr_timer_comp_t *c = h->comp;
    avr_timer_t *t = c->timer;
    uint32_t ocr = a->data[c->r_ocr] | ((uint32_t)a->data[c->r_ocrh] << 8);
    if (t->cs_div_value && ocr <= t->tov_top) {
        c->comp_cycles = (uint64_t)t->cs_div_value * (ocr + 1); /* cycles from BOTTOM */
    }
}

static avr_timer_t *find_timer(char name)
{
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && strcmp(io->kind, "timer") == 0 && ((avr_timer_t *)io)->name == name) {
            return (avr_timer_t *)io;
        }
    }
    return NULL;
}

static int patch_timer1(const char *mcu)
{
    avr_timer_t *t = find_timer('1');
    if (!t) {
        return -1;
    }
    avr_timer_comp_t *cc = &t->comp[AVR_TIMER_COMPC];
    if (!cc->r_ocr && strcmp(mcu, "atmega32u4") == 0) {
        cc->timer = t;
        cc->r_ocr = 0x8C;  /* OCR1CL */
        cc->r_ocrh = 0x8D; /* OCR1CH */
        cc->com.reg = 0x80; /* TCCR1A */
        cc->com.bit = 2;    /* COM1C0 */
        cc->com.mask = 0x3;
        cc->com_pin.reg = 0x25; /* PORTB */
        cc->com_pin.bit = 7;
        cc->com_pin.mask = 1;
        avr_connect_irq(t->io.irq + TIMER_IRQ_OUT_COMP + AVR_TIMER_COMPC,
                        avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 7));
    }
    for (int i = 0; i < AVR_TIMER_COMP_COUNT; ++i) {
        avr_timer_comp_t *c = &t->comp[i];
        if (!c->r_ocr) {
            continue;
        }
        avr_io_addr_t io = AVR_DATA_TO_IO(c->r_ocr);
        ocr_hooks[i].comp = c;
        ocr_hooks[i].orig = avr->io[io].w.c;
        ocr_hooks[i].orig_param = avr->io[io].w.param;
        avr->io[io].w.c = ocr_write;
        avr->io[io].w.param = &ocr_hooks[i];
    }
    return 0;
}

/* Report resets after start-up (the watchdog's, in practice). */
static void (*core_reset)(struct avr_t *);
static int started;

static void on_reset(struct avr_t *a)
{
    if (core_reset) {
        core_reset(a);
    }
    if (started) {
        printf("reset %.3f\n", t_ms(a->cycle));
        for (int i = 0; i < 3; ++i) {
            pins[i].high = 0; /* a reset makes the pins inputs: the pulse in flight is cut */
        }
    }
}

static void on_signal(int sig)
{
    (void)sig;
    stop = 1;
}

static uint64_t wall_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

int main(int argc, char **argv)
{
    const char *mcu = "atmega32u4";
    double speed = 1.0;
    int opt;
    while ((opt = getopt(argc, argv, "m:s:")) != -1) {
        switch (opt) {
        case 'm':
            mcu = optarg;
            break;
        case 's':
            speed = atof(optarg);
            break;
        default:
            fprintf(stderr, "usage: %s [-m MCU] [-s SPEED] FIRMWARE.elf\n", argv[0]);
            return 2;
        }
    }
    if (optind != argc - 1) {
        fprintf(stderr, "usage: %s [-m MCU] [-s SPEED] FIRMWARE.elf\n", argv[0]);
        return 2;
    }
    setvbuf(stdout, NULL, _IOLBF, 0);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[optind], &fw) != 0) {
        fprintf(stderr, "harness: cannot read %s\n", argv[optind]);
        return 1;
    }
    snprintf(fw.mmcu, sizeof fw.mmcu, "%s", mcu);
    fw.frequency = F_CPU_HZ;

    avr = avr_make_mcu_by_name(mcu);
    if (!avr) {
        fprintf(stderr, "harness: simavr does not know MCU '%s'\n", mcu);
        return 1;
    }
    avr_init(avr);
    avr_load_firmware(avr, &fw);

    /* The firmware's serial link: USART1 on the 32U4 (and on USART0 for a 328p build). */
    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, strcmp(mcu, "atmega32u4") == 0 ? '1' : '0');
    printf("pty %s\n", pty.port[0].slavename);

    if (patch_timer1(mcu) != 0) {
        fprintf(stderr, "harness: no timer 1 in simavr's %s\n", mcu);
        return 1;
    }
    for (int i = 0; i < 3; ++i) {
        pins[i].ch = i;
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 5 + i),
                                pin_changed, &pins[i]);
    }

    core_reset = avr->reset;
    avr->reset = on_reset;
    started = 1;

    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);

    const uint64_t start_ns = wall_ns();
    avr_cycle_count_t next_check = CYCLES_PER_MS;
    int state = cpu_Running;
    while (!stop) {
        state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            break;
        }
        if (avr->cycle >= next_check) {
            next_check = avr->cycle + CYCLES_PER_MS;
            check_pins_off();
            if (speed > 0) {
                /* Throttle to real time (times SPEED): sleep while the simulation is ahead. */
                uint64_t sim_ns = (uint64_t)((double)avr->cycle * 1e9 / F_CPU_HZ / speed);
                uint64_t now_ns = wall_ns() - start_ns;
                if (sim_ns > now_ns + 200000u) {
                    struct timespec ts = {0, (long)(sim_ns - now_ns)};
                    nanosleep(&ts, NULL);
                }
            }
        }
    }
    printf("exit %d %.3f\n", state, t_ms(avr->cycle));
    /* No uart_pty_stop(): in simavr 1.6 it can hang joining the pty thread; exiting closes
     * the pty anyway. */
    return state == cpu_Crashed ? 1 : 0;
}
