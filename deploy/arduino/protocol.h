/* The serial protocol's state machine: what to send, what to apply, error latching, timeout.
 *
 * Plain C with no AVR headers, so the host test harness compiles it unchanged. The rules are
 * those of protocol/firmware_logic.py (the Python reference); tests/deploy/test_firmware_host.py checks
 * this module against vectors generated from it (deploy/arduino/test_vectors.json).
 */
#ifndef DCMOTOR_PROTOCOL_H
#define DCMOTOR_PROTOCOL_H

#include <stdbool.h>
#include <stdint.h>

#define PROTOCOL_STATUS_SIZE 4
#define PROTOCOL_PERIOD_MS 20
#define PROTOCOL_TIMEOUT_MS 50
#define PROTOCOL_ACKNOWLEDGE 0x80u
#define PROTOCOL_ERROR_FLAG 0x80u
#define PROTOCOL_ERROR_NONE 0x00u
#define PROTOCOL_ERROR_POWER_UP 0x81u
#define PROTOCOL_ERROR_TIMEOUT 0x82u
#define PROTOCOL_REPLY_MS_MAX 0x7Fu

typedef struct {
    uint8_t last_command; /* applied at the next loop top; 0 at power-up and after a discard */
    uint8_t reply_ms;     /* ms the PC took to answer the last status */
    uint8_t error;        /* latched error code, PROTOCOL_ERROR_NONE when clear */
    bool discard_next;    /* after a timeout: the next byte is stale */
} protocol_state;

typedef struct {
    uint8_t status[PROTOCOL_STATUS_SIZE]; /* the frame to send: counts LE, errors, reply/error */
    uint8_t pwm;                          /* PWM compare value to apply now (0..254) */
    bool reverse;                         /* direction output: bit 7 of the applied command */
} protocol_output;

/* Power-up state: error 0x81 latched, command 0. */
void protocol_init(protocol_state *state);

/* Top of a loop: apply the last command (PWM 0 while an error is latched), clear the latched
 * error if that command was the acknowledge, and build the status. `counts` is the encoder's
 * int16 counter as its two's-complement bit pattern. */
void protocol_begin_loop(protocol_state *state, uint16_t counts, uint8_t quadrature_errors,
                         protocol_output *out);

/* A command byte arrived `elapsed_ms` after the loop top. Returns false when it was discarded
 * as stale (the first byte after a timeout). */
bool protocol_command_received(protocol_state *state, uint8_t command, uint8_t elapsed_ms);

/* No command within PROTOCOL_TIMEOUT_MS: latch 0x82 unless an error is latched, stop the motor
 * (out->pwm = 0, direction kept) and discard the next byte. */
void protocol_timed_out(protocol_state *state, protocol_output *out);

/* Length of a loop whose command came `reply_ms` after its top: 20 ms, or the next 1 ms tick
 * after a late answer. */
uint16_t protocol_loop_period_ms(uint8_t reply_ms);

#endif
