/* Runs build/firmware.elf on simavr's ATmega328P at 16 MHz and lets a test script play the PC
 * and the encoder, in simulated time (deterministic, faster than real time). One command per
 * stdin line, one answer line on stdout:
 *
 *   status LIMIT_US   -> status T0_US T3_US B0 B1 B2 B3 | nostatus T_US
 *                        the next 4 bytes the firmware sent (running until they are there),
 *                        with the simulated times the first and last were written
 *   until T_US        -> at T_US                  run to an absolute simulated time
 *   send BYTE         -> sent T_US                put one byte on the firmware's RX line
 *   encoder BA [CYCLES] -> encoder T_US           set encoder lines A = PB2, B = PB3, then run
 *                                               CYCLES (default ENCODER_EDGE_US) before the next
 *   motor             -> motor T_US PWM_A PWM_B DIR ENABLES
 *                        PWM as driven on the pins (0 while the outputs are disconnected),
 *                        DIR forward|reverse|off from the direction lines, ENABLES 0..3
 *   autoanswer BYTE US -> autoanswer T_US         from now on answer every status with BYTE, US
 *                                               after its last byte was written (for sweeps)
 *   sweep N CYCLES    -> swept T_US               N positive encoder steps, CYCLES apart
 *   quit
 *
 * With --pty it runs in real time instead, the firmware's UART on a new pseudo-terminal whose
 * path it prints first (`pty /dev/pts/N`): a serial program opens that path as it would the
 * Uno's /dev/ttyACM0. stdin then takes only `encoder BA` lines; SIGINT/SIGTERM stop it.
 */
#define _XOPEN_SOURCE 700
#define _DEFAULT_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_cycle_timers.h>
#include <sim_irq.h>

#define F_CPU 16000000u
#define TX_QUEUE 4096
#define ENCODER_EDGE_US 50 /* ~11 kHz of edges: a fast turn of the 11,208-count encoder */

/* ATmega328P data-space addresses of the registers the motor state is read from. */
#define REG_PORTB 0x25
#define REG_PORTC 0x28
#define REG_DDRC 0x27
#define REG_DDRD 0x2A
#define REG_PORTD 0x2B
#define REG_TCCR0A 0x44
#define REG_OCR0A 0x47
#define REG_OCR0B 0x48

static avr_t *avr;
static uint8_t tx_bytes[TX_QUEUE];
static uint64_t tx_times[TX_QUEUE];
static size_t tx_head, tx_tail;
static avr_irq_t *uart_input;
static avr_irq_t *encoder_a, *encoder_b;
static int autoanswer_byte = -1; /* -1: the script answers */
static uint32_t autoanswer_us;
static unsigned frame_position; /* bytes of the current status already written */
static unsigned encoder_pins;
static int pty_master = -1; /* --pty: the firmware's TX goes here instead of the queue */
static volatile sig_atomic_t stop_requested;

static uint64_t now_us(void)
{
    return avr->cycle / (F_CPU / 1000000u);
}

static avr_cycle_count_t send_autoanswer(avr_t *sim, avr_cycle_count_t when, void *param)
{
    (void)sim;
    (void)when;
    (void)param;
    avr_raise_irq(uart_input, (uint32_t)autoanswer_byte);
    return 0;
}

static void uart_output(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    frame_position = (frame_position + 1) % 4;
    if (frame_position == 0 && autoanswer_byte >= 0) {
        avr_cycle_timer_register_usec(avr, autoanswer_us, send_autoanswer, NULL);
    }
    if (pty_master >= 0) {
        uint8_t byte = (uint8_t)value;
        if (write(pty_master, &byte, 1) != 1) {
            /* Nobody reading and the pty buffer full: dropped, as on a real unread serial line. */
        }
        return;
    }
    if (tx_tail - tx_head < TX_QUEUE) {
        tx_bytes[tx_tail % TX_QUEUE] = (uint8_t)value;
        tx_times[tx_tail % TX_QUEUE] = now_us();
        tx_tail++;
    }
}

static int run_until_us(uint64_t target_us)
{
    while (now_us() < target_us) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            return -1;
        }
    }
    return 0;
}

static int run_until_cycle(avr_cycle_count_t target)
{
    while (avr->cycle < target) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            return -1;
        }
    }
    return 0;
}

static int run_until_tx(size_t count, uint64_t limit_us)
{
    while (tx_tail - tx_head < count && now_us() < limit_us) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            return -1;
        }
    }
    return tx_tail - tx_head >= count ? 0 : 1;
}

static void set_encoder(unsigned pins)
{
    encoder_pins = pins & 3u;
    avr_raise_irq(encoder_a, pins & 1u);
    avr_raise_irq(encoder_b, (pins >> 1) & 1u);
}

static void request_stop(int signal_number)
{
    (void)signal_number;
    stop_requested = 1;
}

static uint64_t wall_us(const struct timespec *start)
{
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    int64_t elapsed = (int64_t)(now.tv_sec - start->tv_sec) * 1000000 + (now.tv_nsec - start->tv_nsec) / 1000;
    return (uint64_t)elapsed;
}

/* Real time: run PTY_STEP_US of simulated time, move bytes between the pty and the UART, take
 * encoder lines from stdin, then sleep until the wall clock has caught up. */
#define PTY_STEP_US 250

static int run_pty(void)
{
    int master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) != 0 || unlockpt(master) != 0) {
        perror("firmware_sim: cannot create a pseudo-terminal");
        return 2;
    }
    const char *path = ptsname(master);
    /* Held open so the master never reads EIO while no client has the port open. */
    int slave = path ? open(path, O_RDWR | O_NOCTTY) : -1;
    struct termios raw;
    if (slave < 0 || tcgetattr(slave, &raw) != 0) {
        perror("firmware_sim: cannot open the pseudo-terminal");
        return 2;
    }
    cfmakeraw(&raw);
    tcsetattr(slave, TCSANOW, &raw);
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK);
    signal(SIGINT, request_stop);
    signal(SIGTERM, request_stop);
    signal(SIGPIPE, SIG_IGN);
    pty_master = master;
    printf("pty %s\n", path);

    char line[64];
    size_t line_length = 0;
    struct timespec start;
    clock_gettime(CLOCK_MONOTONIC, &start);
    uint64_t sim_start = now_us();
    while (!stop_requested) {
        if (run_until_us(now_us() + PTY_STEP_US) < 0) {
            fprintf(stderr, "firmware_sim: the simulated MCU crashed\n");
            return 1;
        }
        uint8_t received[64];
        ssize_t count = read(master, received, sizeof received);
        for (ssize_t i = 0; i < count; i++) {
            avr_raise_irq(uart_input, received[i]);
        }
        char input;
        while (read(STDIN_FILENO, &input, 1) == 1) {
            if (input != '\n' && line_length < sizeof line - 1) {
                line[line_length++] = input;
                continue;
            }
            line[line_length] = '\0';
            line_length = 0;
            unsigned pins;
            if (sscanf(line, "encoder %u", &pins) == 1 && pins <= 3) {
                set_encoder(pins);
            } else if (line[0]) {
                fprintf(stderr, "firmware_sim: --pty takes only `encoder BA` lines, got: %s\n", line);
            }
        }
        uint64_t simulated = now_us() - sim_start, elapsed = wall_us(&start);
        if (simulated > elapsed) {
            struct timespec pause = {0, (long)(simulated - elapsed) * 1000};
            while (nanosleep(&pause, &pause) != 0 && errno == EINTR && !stop_requested) {
            }
        }
    }
    close(slave);
    close(master);
    return 0;
}

int main(int argc, char **argv)
{
    bool pty = argc == 3 && !strcmp(argv[1], "--pty");
    if (argc != 2 && !pty) {
        fprintf(stderr, "usage: %s [--pty] FIRMWARE.elf  (commands on stdin)\n", argv[0]);
        return 2;
    }
    const char *elf_path = argv[argc - 1];
    setvbuf(stdout, NULL, _IOLBF, 0); /* one answer per line, seen at once through a pipe */
    elf_firmware_t firmware;
    memset(&firmware, 0, sizeof firmware);
    /* simavr's loader reports on stdout: keep stdout for answers. */
    fflush(stdout);
    int saved_stdout = dup(STDOUT_FILENO);
    dup2(STDERR_FILENO, STDOUT_FILENO);
    int read_result = elf_read_firmware(elf_path, &firmware);
    if (read_result != 0) {
        fprintf(stderr, "firmware_sim: cannot read ELF %s\n", elf_path);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "firmware_sim: simavr has no atmega328p core\n");
        return 2;
    }
    avr_init(avr);
    avr->log = LOG_ERROR;
    firmware.frequency = F_CPU;
    avr_load_firmware(avr, &firmware);
    avr->frequency = F_CPU;
    fflush(stdout);
    dup2(saved_stdout, STDOUT_FILENO);
    close(saved_stdout);

    uint32_t flags = 0; /* no console echo, no wall-clock sleeping while the firmware polls */
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_output, NULL);
    uart_input = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    encoder_a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN2);
    encoder_b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN3);
    set_encoder(0);
    if (pty) {
        return run_pty();
    }

    char line[128];
    while (fgets(line, sizeof line, stdin)) {
        char word[16];
        unsigned long long arg = 0, arg2 = ENCODER_EDGE_US * (F_CPU / 1000000u);
        int fields = sscanf(line, "%15s %llu %llu", word, &arg, &arg2);
        if (fields < 1) {
            continue;
        }
        if (!strcmp(word, "status") && fields == 2) {
            int result = run_until_tx(4, now_us() + arg);
            if (result < 0) {
                printf("crashed %llu\n", (unsigned long long)now_us());
                return 1;
            }
            if (result > 0) {
                printf("nostatus %llu\n", (unsigned long long)now_us());
                continue;
            }
            printf("status %llu %llu", (unsigned long long)tx_times[tx_head % TX_QUEUE],
                   (unsigned long long)tx_times[(tx_head + 3) % TX_QUEUE]);
            for (int i = 0; i < 4; i++, tx_head++) {
                printf(" %u", tx_bytes[tx_head % TX_QUEUE]);
            }
            printf("\n");
        } else if (!strcmp(word, "until") && fields == 2) {
            if (run_until_us(arg) < 0) {
                printf("crashed %llu\n", (unsigned long long)now_us());
                return 1;
            }
            printf("at %llu\n", (unsigned long long)now_us());
        } else if (!strcmp(word, "send") && fields == 2 && arg <= 255) {
            avr_raise_irq(uart_input, (uint32_t)arg);
            printf("sent %llu\n", (unsigned long long)now_us());
        } else if (!strcmp(word, "encoder") && (fields == 2 || fields == 3) && arg <= 3) {
            set_encoder((unsigned)arg);
            if (run_until_cycle(avr->cycle + arg2) < 0) {
                printf("crashed %llu\n", (unsigned long long)now_us());
                return 1;
            }
            printf("encoder %llu\n", (unsigned long long)now_us());
        } else if (!strcmp(word, "motor") && fields == 1) {
            uint8_t tccr0a = avr->data[REG_TCCR0A];
            uint8_t ddrd = avr->data[REG_DDRD];
            unsigned pwm_a = (tccr0a & 0x80u) && (ddrd & 0x40u) ? avr->data[REG_OCR0A] : 0; /* OC0A = PD6 */
            unsigned pwm_b = (tccr0a & 0x20u) && (ddrd & 0x20u) ? avr->data[REG_OCR0B] : 0; /* OC0B = PD5 */
            uint8_t portd = avr->data[REG_PORTD], portb = avr->data[REG_PORTB];
            int forward = (portd & 0x80u) && (portb & 0x01u) && !(portd & 0x10u) && !(portb & 0x02u);
            int reverse = (portd & 0x10u) && (portb & 0x02u) && !(portd & 0x80u) && !(portb & 0x01u);
            unsigned enables = avr->data[REG_PORTC] & avr->data[REG_DDRC] & 0x03u;
            printf("motor %llu %u %u %s %u\n", (unsigned long long)now_us(), pwm_a, pwm_b,
                   forward ? "forward" : reverse ? "reverse" : "off", enables);
        } else if (!strcmp(word, "autoanswer") && fields == 3 && arg <= 255) {
            autoanswer_byte = (int)arg;
            autoanswer_us = (uint32_t)arg2;
            printf("autoanswer %llu\n", (unsigned long long)now_us());
        } else if (!strcmp(word, "sweep") && fields == 3) {
            static const unsigned forward[4] = {0, 2, 3, 1}; /* BA along the positive direction */
            unsigned index = 0;
            while (forward[index] != encoder_pins) {
                index++;
            }
            for (unsigned long long step = 0; step < arg; step++) {
                index = (index + 1) % 4;
                set_encoder(forward[index]);
                if (run_until_cycle(avr->cycle + arg2) < 0) {
                    printf("crashed %llu\n", (unsigned long long)now_us());
                    return 1;
                }
            }
            printf("swept %llu\n", (unsigned long long)now_us());
        } else if (!strcmp(word, "quit")) {
            break;
        } else {
            fprintf(stderr, "firmware_sim: bad command: %s", line);
            return 2;
        }
    }
    return 0;
}
