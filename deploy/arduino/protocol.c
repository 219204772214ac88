/* Protocol state machine; see protocol.h and protocol/firmware_logic.py for the rules. */
#include "protocol.h"

#define MAGNITUDE_MASK 0x7Fu

void protocol_init(protocol_state *state)
{
    state->last_command = 0;
    state->reply_ms = 0;
    state->error = PROTOCOL_ERROR_POWER_UP;
    state->discard_next = false;
}

void protocol_begin_loop(protocol_state *state, uint16_t counts, uint8_t quadrature_errors,
                         protocol_output *out)
{
    uint8_t command = state->last_command;

    out->reverse = (command & PROTOCOL_ERROR_FLAG) != 0;
    /* A latched error locks the motor out; the acknowledge drives zero itself. */
    out->pwm = state->error == PROTOCOL_ERROR_NONE ? (uint8_t)((command & MAGNITUDE_MASK) << 1) : 0;
    if (command == PROTOCOL_ACKNOWLEDGE) {
        state->error = PROTOCOL_ERROR_NONE;
    }

    out->status[0] = (uint8_t)(counts & 0xFFu);
    out->status[1] = (uint8_t)(counts >> 8);
    out->status[2] = quadrature_errors;
    if (state->error != PROTOCOL_ERROR_NONE) {
        out->status[3] = state->error;
    } else {
        out->status[3] = state->reply_ms > PROTOCOL_REPLY_MS_MAX ? PROTOCOL_REPLY_MS_MAX : state->reply_ms;
    }
}

bool protocol_command_received(protocol_state *state, uint8_t command, uint8_t elapsed_ms)
{
    if (state->discard_next) {
        /* It answers a status from before the timeout: stale, so the next loop applies zero. */
        state->discard_next = false;
        state->last_command = 0;
        return false;
    }
    state->last_command = command;
    state->reply_ms = elapsed_ms;
    return true;
}

void protocol_timed_out(protocol_state *state, protocol_output *out)
{
    if (state->error == PROTOCOL_ERROR_NONE) {
        state->error = PROTOCOL_ERROR_TIMEOUT; /* the first error is the one reported */
    }
    state->reply_ms = 0xFF; /* never reported: an error stays latched until the next answer */
    state->discard_next = true;
    out->pwm = 0;
}

uint16_t protocol_loop_period_ms(uint8_t reply_ms)
{
    return reply_ms < PROTOCOL_PERIOD_MS ? PROTOCOL_PERIOD_MS : (uint16_t)(reply_ms + 1u);
}
