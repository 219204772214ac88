/* Hardware layer for the Arduino Uno (ATmega328P, 16 MHz): UART, timers, PWM, pins, encoder
 * interrupt and watchdog. The protocol rules themselves live in protocol.c (plain C).
 *
 * Wiring (that of the steering box the real data were recorded on):
 *   encoder A = PB2 (D10, PCINT2), encoder B = PB3 (D11, PCINT3)
 *   motor driver: PWM on OC0B = PD5 (D5) and OC0A = PD6 (D6), both channels driven together;
 *   driver enables PC0, PC1 (A0, A1); direction lines PD7 + PB0 high = positive,
 *   PD4 + PB1 high = negative.
 *
 * Timing: Timer2 ticks 1 kHz; a loop starts every 20 ms (later if the PC answers late), its top
 * snapshots the encoder, applies the previous command and sends the status. Timer0 is the motor
 * PWM, fast mode at 16 MHz / 8 / 256 = 7.8 kHz.
 *
 * Watchdog: reset mode, 30 ms. It is kicked only inside the main loop's waits (every few
 * microseconds there), so a hang anywhere else resets the MCU: the pins go high-impedance and
 * .init3 below drives the driver lines low before anything else runs; the firmware then starts
 * over reporting the power-up error 0x81, so the PC sees the restart.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <stdbool.h>
#include <stdint.h>

#include "protocol.h"
#include "quadrature.h"

#define BAUD 115200
#define BAUD_TOL 3 /* 16 MHz gives 115200 only within 2.1 % (U2X, UBRR 16), as every Uno does */
#include <util/setbaud.h>

#define ENCODER_SHIFT PB2 /* A = PB2, B = PB3: BA = (PINB >> 2) & 3 */
#define DIRECTION_D_POSITIVE _BV(PD7)
#define DIRECTION_D_NEGATIVE _BV(PD4)
#define DIRECTION_B_POSITIVE _BV(PB0)
#define DIRECTION_B_NEGATIVE _BV(PB1)
#define DRIVER_ENABLES (_BV(PC0) | _BV(PC1))
#define PWM_PINS (_BV(PD5) | _BV(PD6))
#define PWM_OUTPUTS_ON (_BV(COM0A1) | _BV(COM0B1))

static volatile quadrature_state encoder;
static volatile uint8_t ms_ticks; /* free-running 1 kHz tick; 8 bits suffice for the waits */
static bool motor_reverse;

/* After any reset, before .data/.bss set-up: stop the watchdog a watchdog reset leaves running
 * and drive every motor line low, so the motor stays off while the rest of start-up runs. */
void early_stop(void) __attribute__((naked, used, section(".init3")));
void early_stop(void)
{
    MCUSR = 0;
    wdt_disable();
    PORTD &= (uint8_t)~(PWM_PINS | DIRECTION_D_POSITIVE | DIRECTION_D_NEGATIVE);
    PORTB &= (uint8_t)~(DIRECTION_B_POSITIVE | DIRECTION_B_NEGATIVE);
    PORTC &= (uint8_t)~DRIVER_ENABLES;
    DDRD |= PWM_PINS | DIRECTION_D_POSITIVE | DIRECTION_D_NEGATIVE;
    DDRB |= DIRECTION_B_POSITIVE | DIRECTION_B_NEGATIVE;
    DDRC |= DRIVER_ENABLES;
}

ISR(PCINT0_vect)
{
    quadrature_pins_changed(&encoder, (uint8_t)((PINB >> ENCODER_SHIFT) & 3u));
}

ISR(TIMER2_COMPA_vect)
{
    ms_ticks++; /* kept minimal: it delays the encoder interrupt */
}

static void set_direction(bool reverse)
{
    if (reverse) {
        PORTD = (uint8_t)((PORTD & ~DIRECTION_D_POSITIVE) | DIRECTION_D_NEGATIVE);
        PORTB = (uint8_t)((PORTB & ~DIRECTION_B_POSITIVE) | DIRECTION_B_NEGATIVE);
    } else {
        PORTD = (uint8_t)((PORTD & ~DIRECTION_D_NEGATIVE) | DIRECTION_D_POSITIVE);
        PORTB = (uint8_t)((PORTB & ~DIRECTION_B_NEGATIVE) | DIRECTION_B_POSITIVE);
    }
    motor_reverse = reverse;
}

static void motor_apply(uint8_t pwm, bool reverse)
{
    if (reverse != motor_reverse) {
        TCCR0A &= (uint8_t)~PWM_OUTPUTS_ON; /* no drive while the direction lines switch */
        set_direction(reverse);
    }
    OCR0A = pwm;
    OCR0B = pwm;
    if (pwm) {
        TCCR0A |= PWM_OUTPUTS_ON;
    } else {
        /* Fast PWM still emits a one-cycle spike at OCR 0: disconnect, the pins read PORT = 0. */
        TCCR0A &= (uint8_t)~PWM_OUTPUTS_ON;
    }
}

static void hardware_init(void)
{
    /* UART 115200 8N1, polled. */
    UBRR0H = UBRRH_VALUE;
    UBRR0L = UBRRL_VALUE;
#if USE_2X
    UCSR0A = _BV(U2X0);
#else
    UCSR0A = 0;
#endif
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(TXEN0) | _BV(RXEN0);

    /* Timer2: CTC at 16 MHz / 128 / 125 = exactly 1 kHz. */
    TCCR2A = _BV(WGM21);
    OCR2A = 124;
    TIMSK2 = _BV(OCIE2A);
    TCCR2B = _BV(CS22) | _BV(CS20);

    /* Timer0: fast PWM, outputs connected only while the PWM is non-zero (motor_apply). */
    OCR0A = 0;
    OCR0B = 0;
    TCCR0A = _BV(WGM01) | _BV(WGM00);
    TCCR0B = _BV(CS01);

    /* Encoder: pin-change interrupt on A and B, starting from the lines' present state. */
    DDRB &= (uint8_t)~(_BV(PB2) | _BV(PB3));
    quadrature_init((quadrature_state *)&encoder, (uint8_t)((PINB >> ENCODER_SHIFT) & 3u));
    PCMSK0 = _BV(PCINT2) | _BV(PCINT3);
    PCIFR = _BV(PCIF0);
    PCICR = _BV(PCIE0);

    set_direction(false);
    PORTC |= DRIVER_ENABLES;
    wdt_enable(WDTO_30MS);
}

static bool uart_has_byte(void)
{
    return (UCSR0A & _BV(RXC0)) != 0;
}

static void uart_send(const uint8_t *bytes, uint8_t size)
{
    for (uint8_t i = 0; i < size; i++) {
        while (!(UCSR0A & _BV(UDRE0))) {
        }
        UDR0 = bytes[i];
    }
}

static uint8_t ms_since(uint8_t start)
{
    return (uint8_t)(ms_ticks - start);
}

int main(void)
{
    protocol_state protocol;
    protocol_output out;

    hardware_init();
    protocol_init(&protocol);
    sei();

    uint8_t loop_top = ms_ticks;
#ifdef FIRMWARE_TEST_HANG_AFTER_LOOPS
    /* Test builds only (make sim): a main loop that hangs, for the watchdog test in simavr. */
    uint16_t loops = 0;
#endif
    for (;;) {
#ifdef FIRMWARE_TEST_HANG_AFTER_LOOPS
        if (++loops > FIRMWARE_TEST_HANG_AFTER_LOOPS) {
            for (;;) {
            }
        }
#endif
        cli(); /* a consistent 16-bit snapshot */
        uint16_t counts = encoder.counts;
        uint8_t errors = encoder.errors;
        sei();

        protocol_begin_loop(&protocol, counts, errors, &out);
        motor_apply(out.pwm, out.reverse);
        uart_send(out.status, PROTOCOL_STATUS_SIZE);

        while (!uart_has_byte() && ms_since(loop_top) < PROTOCOL_TIMEOUT_MS) {
            wdt_reset();
        }
        if (uart_has_byte()) {
            uint8_t elapsed = ms_since(loop_top);
            protocol_command_received(&protocol, UDR0, elapsed);
            uint16_t period = protocol_loop_period_ms(elapsed); /* elapsed <= 50 here */
            while (ms_since(loop_top) < period) {
                wdt_reset();
            }
            loop_top = (uint8_t)(loop_top + period);
        } else {
            protocol_timed_out(&protocol, &out);
            motor_apply(out.pwm, out.reverse);
            /* Send nothing more until the PC answers (its late byte resynchronises us); the
             * motor is off, so waiting here is safe and the watchdog is kept quiet. */
            while (!uart_has_byte()) {
                wdt_reset();
            }
            uint8_t arrival = ms_ticks;
            protocol_command_received(&protocol, UDR0, 0xFF);
            while (ms_ticks == arrival) {
                wdt_reset();
            }
            loop_top = ms_ticks;
        }
    }
}
