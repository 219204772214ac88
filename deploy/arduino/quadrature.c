/* The quadrature transition table; see quadrature.h. */
#include "quadrature.h"

#define X QUADRATURE_INVALID

/* Rows: previous BA; columns: current BA (00 01 10 11). Along the positive sequence
 * 00 -> 10 -> 11 -> 01 each step forward is +1, each step back -1, two steps (both lines) X. */
const int8_t quadrature_steps[16] = {
    /* from 00 */  0, -1, +1,  X,
    /* from 01 */ +1,  0,  X, -1,
    /* from 10 */ -1,  X,  0, +1,
    /* from 11 */  X, +1, -1,  0,
};

void quadrature_init(quadrature_state *state, uint8_t pins)
{
    state->pins = pins & 3u;
    state->counts = 0;
    state->errors = 0;
}
