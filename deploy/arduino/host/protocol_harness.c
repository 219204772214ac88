/* Host test harness: drives protocol.c and quadrature.c with events read from stdin, one per
 * line, and prints what the firmware would do, one line per event. tests/deploy/test_firmware_host.py
 * feeds it deploy/arduino/test_vectors.json and compares with the Python reference.
 *
 *   reset                      -> (nothing)      power-up state, encoder at BA 00, counts 0
 *   quadinit PINS COUNTS ERRORS -> (nothing)     set the encoder state directly
 *   quad PINS                  -> quad COUNTS ERRORS
 *   loop                       -> status B0 B1 B2 B3 pwm PWM reverse 0|1
 *   cmd BYTE ELAPSED_MS        -> cmd period MS | cmd discarded
 *   timeout                    -> timeout pwm PWM
 *   period REPLY_MS            -> period MS
 */
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../protocol.h"
#include "../quadrature.h"

static long line_number;

static void fail(const char *message, const char *line)
{
    fprintf(stderr, "protocol_harness: stdin line %ld: %s: %s\n", line_number, message, line);
    exit(2);
}

static long parse_field(const char *text, long min, long max, const char *name, const char *line)
{
    char *end = NULL;
    errno = 0;
    long value = strtol(text, &end, 0);
    if (errno || end == text || *end != '\0' || value < min || value > max) {
        char message[96];
        snprintf(message, sizeof message, "%s must be an integer in %ld..%ld", name, min, max);
        fail(message, line);
    }
    return value;
}

static int16_t as_signed(uint16_t bits)
{
    return bits >= 0x8000u ? (int16_t)(-(int32_t)(0x10000u - bits)) : (int16_t)bits;
}

static uint16_t as_bits(long counts)
{
    return (uint16_t)(counts < 0 ? counts + 0x10000L : counts);
}

int main(void)
{
    protocol_state protocol;
    protocol_output out;
    quadrature_state encoder;
    char line[256];

    protocol_init(&protocol);
    quadrature_init(&encoder, 0);
    memset(&out, 0, sizeof out);

    while (fgets(line, sizeof line, stdin)) {
        line_number++;
        line[strcspn(line, "\r\n")] = '\0';
        char copy[256];
        memcpy(copy, line, sizeof copy);
        char *fields[4] = {0};
        int count = 0;
        for (char *token = strtok(copy, " "); token; token = strtok(NULL, " ")) {
            if (count == 4) {
                fail("too many fields", line);
            }
            fields[count++] = token;
        }
        if (count == 0) {
            continue;
        }
        const char *event = fields[0];
        if (!strcmp(event, "reset") && count == 1) {
            protocol_init(&protocol);
            quadrature_init(&encoder, 0);
        } else if (!strcmp(event, "quadinit") && count == 4) {
            encoder.pins = (uint8_t)parse_field(fields[1], 0, 3, "PINS", line);
            encoder.counts = as_bits(parse_field(fields[2], -32768, 32767, "COUNTS", line));
            encoder.errors = (uint8_t)parse_field(fields[3], 0, 255, "ERRORS", line);
        } else if (!strcmp(event, "quad") && count == 2) {
            quadrature_pins_changed(&encoder, (uint8_t)parse_field(fields[1], 0, 3, "PINS", line));
            printf("quad %d %u\n", as_signed(encoder.counts), (unsigned)encoder.errors);
        } else if (!strcmp(event, "loop") && count == 1) {
            protocol_begin_loop(&protocol, encoder.counts, encoder.errors, &out);
            printf("status %02x %02x %02x %02x pwm %u reverse %d\n", out.status[0], out.status[1],
                   out.status[2], out.status[3], (unsigned)out.pwm, out.reverse ? 1 : 0);
        } else if (!strcmp(event, "cmd") && count == 3) {
            uint8_t command = (uint8_t)parse_field(fields[1], 0, 255, "BYTE", line);
            uint8_t elapsed = (uint8_t)parse_field(fields[2], 0, 255, "ELAPSED_MS", line);
            if (protocol_command_received(&protocol, command, elapsed)) {
                printf("cmd period %u\n", (unsigned)protocol_loop_period_ms(elapsed));
            } else {
                printf("cmd discarded\n");
            }
        } else if (!strcmp(event, "timeout") && count == 1) {
            protocol_timed_out(&protocol, &out);
            printf("timeout pwm %u\n", (unsigned)out.pwm);
        } else if (!strcmp(event, "period") && count == 2) {
            printf("period %u\n",
                   (unsigned)protocol_loop_period_ms((uint8_t)parse_field(fields[1], 0, 255, "REPLY_MS", line)));
        } else {
            fail("unknown event or wrong number of fields", line);
        }
    }
    return ferror(stdin) ? 1 : 0;
}
