/* uart0.c -- interrupt-driven USART0 with receive and transmit rings (see uart0.h). */
#include <avr/io.h>
#include <avr/interrupt.h>
#include <util/atomic.h>
#include "uart0.h"

#if (UART0_RX_SIZE & (UART0_RX_SIZE - 1)) || (UART0_TX_SIZE & (UART0_TX_SIZE - 1)) || \
    UART0_RX_SIZE > 256 || UART0_TX_SIZE > 256
#error "uart0 ring sizes must be powers of two, at most 256"
#endif

static volatile uint8_t rx_buf[UART0_RX_SIZE];
static volatile uint8_t rx_head, rx_tail;   /* head: ISR writes, tail: main reads */
static volatile uint8_t tx_buf[UART0_TX_SIZE];
static volatile uint8_t tx_head, tx_tail;   /* head: main writes, tail: ISR sends */
static volatile uint16_t rx_dropped;

void uart0_begin(uint32_t baud)
{
    uint16_t ubrr = (uint16_t)((F_CPU / 4 / baud - 1) / 2);   /* U2X: F_CPU / (8 (UBRR + 1)) */
    UCSR0B = 0;
    UCSR0A = _BV(U2X0);
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

ISR(USART0_RX_vect)
{
    uint8_t status = UCSR0A;
    uint8_t c = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (UART0_RX_SIZE - 1));
    if ((status & (_BV(FE0) | _BV(UPE0))) || next == rx_tail) {
        rx_dropped++;
        return;
    }
    rx_buf[rx_head] = c;
    rx_head = next;
}

ISR(USART0_UDRE_vect)
{
    if (tx_head != tx_tail) {
        UDR0 = tx_buf[tx_tail];
        tx_tail = (uint8_t)((tx_tail + 1) & (UART0_TX_SIZE - 1));
    }
    if (tx_head == tx_tail) UCSR0B &= (uint8_t)~_BV(UDRIE0);
}

uint8_t uart0_available(void)
{
    return (uint8_t)((rx_head - rx_tail) & (UART0_RX_SIZE - 1));
}

uint8_t uart0_read(void)
{
    uint8_t c = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1) & (UART0_RX_SIZE - 1));
    return c;
}

uint8_t uart0_room(void)
{
    return (uint8_t)(UART0_TX_SIZE - 1 - ((tx_head - tx_tail) & (UART0_TX_SIZE - 1)));
}

void uart0_write(uint8_t c)
{
    tx_buf[tx_head] = c;
    tx_head = (uint8_t)((tx_head + 1) & (UART0_TX_SIZE - 1));
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { UCSR0B |= _BV(UDRIE0); }
}

uint16_t uart0_rx_dropped(void)
{
    uint16_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { n = rx_dropped; }
    return n;
}
