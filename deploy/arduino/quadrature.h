/* Quadrature decoding of the encoder's A and B lines, one call per pin change.
 *
 * Plain C with no AVR headers (host-tested). Pin state is BA: B = bit 1, A = bit 0. Positive
 * rotation is the Gray sequence 00 -> 10 -> 11 -> 01 -> 00, one count per edge (11,208 counts
 * per revolution). Both lines changing at once cannot be resolved: one error, no count.
 */
#ifndef DCMOTOR_QUADRATURE_H
#define DCMOTOR_QUADRATURE_H

#include <stdint.h>

#define QUADRATURE_INVALID 2 /* table entry for a jump of both lines */

typedef struct {
    uint8_t pins;    /* last BA state seen */
    uint16_t counts; /* int16 position counter as its bit pattern (wraps without overflow UB) */
    uint8_t errors;  /* unresolvable transitions, wrapping */
} quadrature_state;

/* Indexed by (previous BA << 2) | current BA: +1, -1, 0 or QUADRATURE_INVALID. */
extern const int8_t quadrature_steps[16];

void quadrature_init(quadrature_state *state, uint8_t pins);

/* Kept inline: it runs in the pin-change interrupt on every encoder edge. */
static inline void quadrature_pins_changed(volatile quadrature_state *state, uint8_t pins)
{
    int8_t step = quadrature_steps[((state->pins & 3u) << 2) | (pins & 3u)];
    state->pins = pins & 3u;
    if (step == QUADRATURE_INVALID) {
        state->errors = (uint8_t)(state->errors + 1u);
    } else {
        state->counts = (uint16_t)(state->counts + (uint16_t)(int16_t)step);
    }
}

#endif
