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
 *   firmware's failsafe timing mean the same as on the board. Where the machine cannot keep
 *   up it runs slower, never faster to catch up (see the throttle in main).
 * - Measures the servo pulses on the timer output pins PB5/PB6/PB7 (OC1A/B/C = D9/D10/D11)
 *   through simavr's port pin IRQs and prints, whenever a pulse width changes,
 *       pulse CH WIDTH_CYCLES PERIOD_CYCLES T_MS
 *   (CH 0..2, widths and periods in CPU cycles of 62.5 ns: 8 cycles = one 0.5 us tick,
 *   T_MS = simulated time of the falling edge) and "pulse CH off T_MS LAST_RISE_MS" when a
 *   pin has had no rising edge for 25 ms (outputs released; LAST_RISE_MS: start of the last
 *   pulse).
 * - Prints "reset T_MS CAUSE" when the firmware restarts (CAUSE: watchdog, external, power),
 *   "exit STATE T_MS" when simavr stops.
 * - Prints "timer1 T_MS" when Timer1 starts counting (its clock select goes from off to on):
 *   the origin of the firmware's servo period grid on the simulated clock.
 * - Prints "rx0 T_MS" when the firmware reads a 0x00 byte (a frame delimiter) from UDR1: the
 *   moment a frame is complete for the firmware, for latency measurements.
 * - With -i VECTOR: prints "isr VECTOR CYCLES T_MS" for every run of that interrupt vector
 *   (CYCLES from the vector jump to the RETI, i.e. the handler's own time; T_MS at entry).
 * - EEPROM: a byte write keeps EEPE set for 3.4 ms, as on the chip (simavr 1.6 writes
 *   instantly), and prints "eeprom ADDR VALUE T_MS".
 * - -b emulates the Caterina bootloader that precedes the sketch on an Arduino Micro: after
 *   every reset MCUSR reads 0 (Caterina clears it) and the RAM Caterina's own start-up uses
 *   (its .data/.bss from 0x100, the top of the stack, the boot key at 0x800) is overwritten.
 * - Commands on stdin, one per line: "reset" (external reset now), "power" (power cycle: RAM
 *   lost, EEPROM kept), "reset_after_eeprom K" (external reset right after the K-th EEPROM
 *   byte write from now on: a reset in the middle of a save), "now" (prints "now T_MS", the
 *   simulated time when the command is read: every line printed before it is older).
 * - -S FILE: a timed byte stream instead of (besides) the pty: lines "T_MS HEX", the bytes
 *   fed to the UART one byte time (10 bits) apart from T_MS after Timer1 started, so both
 *   firmwares of tests/test_firmware.py (this one and the Python model) get the very same
 *   stream at known times. -t T_MS stops the run at that simulated time (use with -s 0).
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "avr_eeprom.h"
#include "avr_ioport.h"
#include "avr_timer.h"
#include "avr_uart.h"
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
 * simavr 1.6 fixes for Timer1 and Timer3 (kept here so the firmware stays honest AVR code):
 *
 * 1. An OCRnx write does not reach the comparator (in the PWM modes, and in normal mode
 *    after the timer started): the compare time (comp_cycles) is only computed when the
 *    timer is (re)configured, so the pin would keep the pulse width that was in force at
 *    TCCRnB time. We hook the OCRnxL writes (the low byte is written last and triggers the
 *    16-bit update) and update comp_cycles; simavr schedules the comparators from comp_cycles
 *    at each overflow (and at each TCNTn write), so the new width applies from the next
 *    period on, like the chip's double-buffered OCR1x (and as the firmware uses Timer3: it
 *    writes OCR3A, then TCNT3).
 * 2. An ICR1 write (TOP in mode 14) is ignored: the period stays what it was at TCCR1B time.
 *    The chip applies a new TOP at once (ICR1 is not double-buffered); the firmware writes it
 *    right after BOTTOM. We hook the ICR1L write, set the new TOP and period and re-schedule
 *    the running period through simavr's own TCNT1 write path at the current count.
 * 3. Its ATmega32U4 model has no third comparator (OC1C on PB7). We describe it: OCR1C at
 *    0x8C/0x8D, COM1C1:0 = TCCR1A (0x80) bits 3:2, output on PORTB (0x25) bit 7, as in the
 *    ATmega32U4 datasheet; the interrupt vector is left out (the firmware does not use it).
 */
typedef struct {
    avr_timer_comp_t *comp;
    avr_io_write_t orig;
    void *orig_param;
} ocr_hook_t;
static ocr_hook_t ocr_hooks[2][AVR_TIMER_COMP_COUNT]; /* Timer1, Timer3 */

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

static void hook_ocrs(avr_timer_t *t, ocr_hook_t *hooks)
{
    for (int i = 0; i < AVR_TIMER_COMP_COUNT; ++i) {
        avr_timer_comp_t *c = &t->comp[i];
        if (!c->r_ocr) {
            continue;
        }
        c->timer = t;
        avr_io_addr_t io = AVR_DATA_TO_IO(c->r_ocr);
        hooks[i].comp = c;
        hooks[i].orig = avr->io[io].w.c;
        hooks[i].orig_param = avr->io[io].w.param;
        avr->io[io].w.c = ocr_write;
        avr->io[io].w.param = &hooks[i];
    }
}

static avr_timer_t *icr_timer;
static avr_io_write_t icr_orig;
static void *icr_orig_param;

static void icr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)param;
    if (icr_orig) {
        icr_orig(a, addr, v, icr_orig_param);
    } else {
        a->data[addr] = v;
    }
    avr_timer_t *t = icr_timer;
    uint32_t top = a->data[t->r_icr] | ((uint32_t)a->data[t->r_icrh] << 8);
    if (!t->cs_div_value || !t->tov_cycles || top == t->tov_top || top < 2) {
        return;
    }
    /* the count now, on the old period, then the new TOP; re-base via a TCNT1 write of that
     * count (simavr's TCNT write handler cancels and re-schedules the overflow and the
     * comparators from it) */
    uint32_t tcnt = (uint32_t)((a->cycle - t->tov_base) / t->cs_div_value);
    t->tov_top = (uint16_t)top;
    t->tov_cycles = (uint64_t)t->cs_div_value * (top + 1);
    for (int i = 0; i < AVR_TIMER_COMP_COUNT; ++i) {
        avr_timer_comp_t *c = &t->comp[i];
        if (c->r_ocr) {
            uint32_t ocr = a->data[c->r_ocr] | ((uint32_t)a->data[c->r_ocrh] << 8);
            c->comp_cycles = ocr <= top ? (uint64_t)t->cs_div_value * (ocr + 1) : 0;
        }
    }
    if (tcnt > top) {
        tcnt = 0;
    }
    avr_io_addr_t lo = AVR_DATA_TO_IO(t->r_tcnt), hi = AVR_DATA_TO_IO(t->r_tcnth);
    if (avr->io[hi].w.c) {
        avr->io[hi].w.c(a, t->r_tcnth, (uint8_t)(tcnt >> 8), avr->io[hi].w.param);
    } else {
        a->data[t->r_tcnth] = (uint8_t)(tcnt >> 8);
    }
    avr->io[lo].w.c(a, t->r_tcnt, (uint8_t)tcnt, avr->io[lo].w.param);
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
    hook_ocrs(t, ocr_hooks[0]);
    avr_timer_t *t3 = find_timer('3');
    if (t3) {
        hook_ocrs(t3, ocr_hooks[1]);
    }
    /* ICR1 (TOP) */
    icr_timer = t;
    avr_io_addr_t io = AVR_DATA_TO_IO(t->r_icr);
    icr_orig = avr->io[io].w.c;
    icr_orig_param = avr->io[io].w.param;
    avr->io[io].w.c = icr_write;
    avr->io[io].w.param = NULL;
    return 0;
}

/* ---- resets: watchdog (from simavr), and external / power cycle (commands) ------------------ */

enum { CAUSE_WATCHDOG, CAUSE_EXTERNAL, CAUSE_POWER };
static const char *const cause_name[] = {"watchdog", "external", "power"};
static int pending_cause = CAUSE_WATCHDOG; /* what the next avr_reset() is */
static int bootloader;                     /* -b: emulate Caterina */
static void (*core_reset)(struct avr_t *);
static int started;
static unsigned rng = 12345u;

static uint8_t rnd8(void)
{
    rng = rng * 1103515245u + 12345u;
    return (uint8_t)(rng >> 16);
}

/* Caterina runs before the sketch on every reset (BOOTRST fuse). Its start-up initialises its
 * own .data/.bss (from 0x100; its globals and LUFA's are well under 128 bytes), uses the top
 * of the stack, reads and clears the boot key at 0x800, and clears MCUSR. Model that: what
 * the firmware keeps across resets must live outside these bytes. */
static void caterina_clobber(void)
{
    for (unsigned a = 0x100; a < 0x180; ++a) {
        avr->data[a] = rnd8();
    }
    for (unsigned a = avr->ramend - 127u; a <= avr->ramend; ++a) {
        avr->data[a] = rnd8();
    }
    avr->data[0x800] = avr->data[0x801] = 0;
}

static void on_reset(struct avr_t *a)
{
    if (core_reset) {
        core_reset(a);
    }
    if (!started) {
        return;
    }
    int cause = pending_cause;
    pending_cause = CAUSE_WATCHDOG; /* the only reset simavr makes by itself */
    printf("reset %.3f %s\n", t_ms(a->cycle), cause_name[cause]);
    for (int i = 0; i < 3; ++i) {
        pins[i].high = 0; /* a reset makes the pins inputs: the pulse in flight is cut */
    }
    /* avr_reset() has just cleared the I/O registers, MCUSR included: set the flag of this
     * reset as the chip does (the watchdog module, reset after us, then keeps the watchdog
     * running at 16 ms after a watchdog reset, also as the chip does). Caterina would clear
     * it again, and disable the watchdog, before the sketch runs. */
    if (bootloader) {
        caterina_clobber();
        return;
    }
    const avr_regbit_t *flag = cause == CAUSE_WATCHDOG ? &a->reset_flags.wdrf
                               : cause == CAUSE_EXTERNAL ? &a->reset_flags.extrf
                                                         : &a->reset_flags.porf;
    avr_regbit_set(a, *flag);
}

static void power_cycle(void)
{
    /* RAM content after power-up is undefined; random bytes make any marker the firmware
     * keeps in .noinit look invalid, as it must. */
    for (unsigned a = avr->ioend + 1u; a <= avr->ramend; ++a) {
        avr->data[a] = rnd8();
    }
    pending_cause = CAUSE_POWER;
    avr_reset(avr);
}

/* ---- UDR1 reads: when the firmware gets a frame delimiter ----------------------------------- */

static avr_io_read_t udr_orig_read;
static void *udr_orig_param;

static uint8_t udr_read(struct avr_t *a, avr_io_addr_t addr, void *param)
{
    (void)param;
    uint8_t v = udr_orig_read ? udr_orig_read(a, addr, udr_orig_param) : a->data[addr];
    if (v == 0) {
        printf("rx0 %.4f\n", t_ms(a->cycle));
    }
    return v;
}

static void hook_udr(char uart)
{
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && strcmp(io->kind, "uart") == 0 && ((avr_uart_t *)io)->name == uart) {
            avr_io_addr_t r = AVR_DATA_TO_IO(((avr_uart_t *)io)->r_udr);
            udr_orig_read = avr->io[r].r.c;
            udr_orig_param = avr->io[r].r.param;
            avr->io[r].r.c = udr_read;
            avr->io[r].r.param = NULL;
            return;
        }
    }
}

/* ---- TCCR1B writes: when Timer1 starts (the origin of the firmware's period grid) ----------- */

static avr_io_write_t tccr_orig_write;
static void *tccr_orig_param;
static avr_timer_t *timer1;
static avr_cycle_count_t timer1_start; /* cycle Timer1 started (0: not yet) */

static void tccr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)param;
    uint8_t was = (uint8_t)avr_regbit_get_array(a, timer1->cs, 3);
    if (tccr_orig_write) {
        tccr_orig_write(a, addr, v, tccr_orig_param);
    } else {
        a->data[addr] = v;
    }
    if (!was && avr_regbit_get_array(a, timer1->cs, 3)) {
        printf("timer1 %.4f\n", t_ms(a->cycle));
        timer1_start = a->cycle;
    }
}

static void hook_tccr1b(void)
{
    avr_io_addr_t r = AVR_DATA_TO_IO(timer1->cs[0].reg);
    tccr_orig_write = avr->io[r].w.c;
    tccr_orig_param = avr->io[r].w.param;
    avr->io[r].w.c = tccr_write;
    avr->io[r].w.param = NULL;
}

/* ---- EEPROM: 3.4 ms per byte write, like the chip; reset in the middle of a save ------------ */

static avr_eeprom_t *eeprom;
static avr_io_write_t eecr_orig_write;
static void *eecr_orig_param;
static long reset_after_writes = -1; /* external reset after this many more byte writes */
static int reset_now;

static avr_cycle_count_t eepe_clear(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)when;
    (void)param;
    avr_regbit_clear(a, eeprom->eepe);
    return 0;
}

static void eecr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)param;
    int writing = avr_regbit_get(a, eeprom->eempe) && avr_regbit_from_value(a, eeprom->eepe, v);
    uint16_t ee = (uint16_t)(a->data[eeprom->r_eearl] | (a->data[eeprom->r_eearh] << 8));
    eecr_orig_write(a, addr, v, eecr_orig_param);
    if (!writing) {
        return;
    }
    printf("eeprom %u %u %.3f\n", ee, eeprom->eeprom[ee], t_ms(a->cycle));
    avr_regbit_set(a, eeprom->eepe); /* busy, as the chip is for 3.4 ms */
    avr_cycle_timer_register_usec(a, 3400, eepe_clear, NULL);
    if (reset_after_writes > 0 && --reset_after_writes == 0) {
        reset_now = 1; /* not from inside an I/O callback: the main loop does it */
        reset_after_writes = -1;
    }
}

static void hook_eeprom(void)
{
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && strcmp(io->kind, "eeprom") == 0) {
            eeprom = (avr_eeprom_t *)io;
            avr_io_addr_t r = AVR_DATA_TO_IO(eeprom->r_eecr);
            eecr_orig_write = avr->io[r].w.c;
            eecr_orig_param = avr->io[r].w.param;
            avr->io[r].w.c = eecr_write;
            avr->io[r].w.param = NULL;
            return;
        }
    }
}

/* ---- interrupt handler durations (-i VECTOR) ------------------------------------------------ */

#define MAX_WATCH 4
static int watch_vec[MAX_WATCH], n_watch;
static int in_isr = -1; /* index into watch_vec of the handler running, or -1 */
static avr_cycle_count_t isr_start;

static void watch_isr(void)
{
    if (in_isr < 0) {
        if (avr->sreg[S_I]) {
            return;
        }
        for (int i = 0; i < n_watch; ++i) {
            if (avr->pc == (avr_flashaddr_t)watch_vec[i] * avr->vector_size) {
                in_isr = i;
                isr_start = avr->cycle;
            }
        }
    } else if (avr->sreg[S_I]) { /* RETI (the handlers do not re-enable interrupts) */
        printf("isr %d %llu %.4f\n", watch_vec[in_isr], (unsigned long long)(avr->cycle - isr_start),
               t_ms(isr_start));
        in_isr = -1;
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

/* ---- a timed byte stream (-S) ------------------------------------------------------------ */

typedef struct {
    double t_ms; /* after Timer1 started */
    uint8_t *bytes;
    size_t n;
} chunk_t;

static chunk_t *script;
static size_t script_len, script_pos, script_byte;
static avr_irq_t *uart_in;
static avr_uart_t *uart_io;

static int load_script(const char *path)
{
    FILE *f = fopen(path, "r");
    if (!f) {
        perror(path);
        return -1;
    }
    char line[4096];
    size_t cap = 0;
    while (fgets(line, sizeof line, f)) {
        double t;
        char hex[4000];
        if (line[0] == '#' || sscanf(line, "%lf %3999s", &t, hex) != 2) {
            continue;
        }
        if (script_len == cap) {
            cap = cap ? 2 * cap : 64;
            script = realloc(script, cap * sizeof *script);
        }
        size_t n = strlen(hex) / 2;
        chunk_t *c = &script[script_len++];
        c->t_ms = t;
        c->n = n;
        c->bytes = malloc(n ? n : 1);
        for (size_t i = 0; i < n; ++i) {
            unsigned v;
            sscanf(hex + 2 * i, "%2x", &v);
            c->bytes[i] = (uint8_t)v;
        }
    }
    fclose(f);
    return 0;
}

/* Feed the next byte when its time has come: one UART frame (10 bits at the firmware's
 * baud rate) after the previous byte of its chunk. */
static void feed_script(void)
{
    if (script_pos >= script_len || !timer1_start) {
        return;
    }
    chunk_t *c = &script[script_pos];
    avr_cycle_count_t per_byte = uart_io && uart_io->cycles_per_byte ? uart_io->cycles_per_byte : 1360;
    avr_cycle_count_t due = timer1_start + (avr_cycle_count_t)(c->t_ms * CYCLES_PER_MS) +
                            script_byte * per_byte;
    if (avr->cycle < due) {
        return;
    }
    if (script_byte < c->n) {
        avr_raise_irq(uart_in, c->bytes[script_byte]);
    }
    if (++script_byte >= c->n) {
        script_byte = 0;
        ++script_pos;
    }
}

/* ---- commands on stdin ---------------------------------------------------------------------- */

static void poll_stdin(void)
{
    static char line[128];
    static size_t len;
    struct pollfd pfd = {0, POLLIN, 0};
    while (poll(&pfd, 1, 0) > 0 && (pfd.revents & POLLIN)) {
        char c;
        if (read(0, &c, 1) != 1) {
            return; /* EOF: no more commands */
        }
        if (c != '\n') {
            if (len < sizeof line - 1) {
                line[len++] = c;
            }
            continue;
        }
        line[len] = 0;
        len = 0;
        long k;
        if (strcmp(line, "reset") == 0) {
            pending_cause = CAUSE_EXTERNAL;
            avr_reset(avr);
        } else if (strcmp(line, "power") == 0) {
            power_cycle();
        } else if (strcmp(line, "now") == 0) {
            /* the simulated clock, for a test that waits on the firmware's time rather than
             * the wall clock (simavr may run slower than real time on a loaded machine) */
            printf("now %.4f\n", t_ms(avr->cycle));
        } else if (sscanf(line, "reset_after_eeprom %ld", &k) == 1 && k > 0) {
            reset_after_writes = k;
        } else {
            fprintf(stderr, "harness: unknown command '%s'\n", line);
        }
    }
}

int main(int argc, char **argv)
{
    const char *mcu = "atmega32u4";
    double speed = 1.0;
    int opt;
    const char *script_path = NULL;
    double stop_ms = 0;
    while ((opt = getopt(argc, argv, "m:s:i:bS:t:")) != -1) {
        switch (opt) {
        case 'S':
            script_path = optarg;
            break;
        case 't':
            stop_ms = atof(optarg);
            break;
        case 'i':
            if (n_watch < MAX_WATCH) {
                watch_vec[n_watch++] = atoi(optarg);
            }
            break;
        case 'b':
            bootloader = 1;
            break;
        case 'm':
            mcu = optarg;
            break;
        case 's':
            speed = atof(optarg);
            break;
        default:
            fprintf(stderr, "usage: %s [-m MCU] [-s SPEED] [-i VECTOR] [-b] [-S SCRIPT] [-t T_MS] FIRMWARE.elf\n", argv[0]);
            return 2;
        }
    }
    if (optind != argc - 1) {
        fprintf(stderr, "usage: %s [-m MCU] [-s SPEED] [-i VECTOR] [-b] [-S SCRIPT] [-t T_MS] FIRMWARE.elf\n", argv[0]);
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
    for (unsigned a = avr->ioend + 1u; a <= avr->ramend; ++a) {
        avr->data[a] = rnd8(); /* RAM is undefined at power-up (simavr zeroes it) */
    }
    if (bootloader) {
        avr_regbit_clear(avr, avr->reset_flags.porf); /* Caterina cleared MCUSR */
        caterina_clobber();
    }

    /* The firmware's serial link: USART1 on the 32U4 (and on USART0 for a 328p build). */
    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, strcmp(mcu, "atmega32u4") == 0 ? '1' : '0');
    printf("pty %s\n", pty.port[0].slavename);

    if (patch_timer1(mcu) != 0) {
        fprintf(stderr, "harness: no timer 1 in simavr's %s\n", mcu);
        return 1;
    }
    timer1 = find_timer('1');
    hook_tccr1b();
    char uart_name = strcmp(mcu, "atmega32u4") == 0 ? '1' : '0';
    hook_udr(uart_name);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ(uart_name), UART_IRQ_INPUT);
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && strcmp(io->kind, "uart") == 0 && ((avr_uart_t *)io)->name == uart_name) {
            uart_io = (avr_uart_t *)io;
        }
    }
    if (script_path && load_script(script_path) != 0) {
        return 1;
    }
    hook_eeprom();
    if (!eeprom) {
        fprintf(stderr, "harness: no EEPROM in simavr's %s\n", mcu);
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

    uint64_t start_ns = wall_ns();
    avr_cycle_count_t next_check = CYCLES_PER_MS;
    int state = cpu_Running;
    while (!stop) {
        state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            break;
        }
        if (n_watch) {
            watch_isr();
        }
        if (script_len) {
            feed_script();
        }
        if (stop_ms > 0 && avr->cycle >= (avr_cycle_count_t)(stop_ms * CYCLES_PER_MS)) {
            break;
        }
        if (reset_now) {
            reset_now = 0;
            pending_cause = CAUSE_EXTERNAL;
            avr_reset(avr);
        }
        if (avr->cycle >= next_check) {
            next_check = avr->cycle + CYCLES_PER_MS;
            check_pins_off();
            poll_stdin();
            if (speed > 0) {
                /* Throttle to real time (times SPEED): sleep while the simulation is ahead.
                 * When it has fallen behind (a loaded machine), it does not sprint to catch
                 * up: the lag beyond 2 ms is written off, so the simulated time never runs
                 * faster than SPEED x real time and a host's silence of T on the wall clock
                 * is at most T (plus 2 ms) on the firmware's clock -- never a failsafe the
                 * host did not cause. */
                uint64_t sim_ns = (uint64_t)((double)avr->cycle * 1e9 / F_CPU_HZ / speed);
                uint64_t now_ns = wall_ns() - start_ns;
                if (sim_ns > now_ns + 200000u) {
                    struct timespec ts = {0, (long)(sim_ns - now_ns)};
                    nanosleep(&ts, NULL);
                } else if (now_ns > sim_ns + 2000000u) {
                    start_ns += now_ns - sim_ns - 2000000u;
                }
            }
        }
    }
    printf("exit %d %.3f\n", state, t_ms(avr->cycle));
    /* No uart_pty_stop(): in simavr 1.6 it can hang joining the pty thread; exiting closes
     * the pty anyway. */
    return state == cpu_Crashed ? 1 : 0;
}
