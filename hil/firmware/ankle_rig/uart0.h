/* uart0.h -- interrupt-driven USART0 (the Mega2560's USB serial) with its buffer sizes set here.
 *
 * The firmware does not use the Arduino core's HardwareSerial: its buffer sizes are fixed when the
 * core is compiled (64 B in a stock IDE or arduino-builder build), so the sketch could not be sure
 * of them. With this driver every build (hil/Makefile, arduino-builder, the IDE) has the same
 * 256-byte receive ring (a burst of 40 setpoints at 250 kbaud arrives whole) and 128-byte transmit
 * ring, the ones the emulator tests run.
 */
#ifndef ANKLE_RIG_UART0_H
#define ANKLE_RIG_UART0_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define UART0_RX_SIZE 256   /* power of two, at most 256 */
#define UART0_TX_SIZE 128

void uart0_begin(uint32_t baud);   /* 8N1, double speed (as Serial.begin does) */
uint8_t uart0_available(void);     /* bytes waiting to be read */
uint8_t uart0_read(void);          /* next byte; call only when uart0_available() > 0 */
uint8_t uart0_room(void);          /* bytes that uart0_write can queue without waiting */
void uart0_write(uint8_t c);       /* queue one byte; call only when uart0_room() > 0 */
uint16_t uart0_rx_dropped(void);   /* bytes lost: ring full, framing or parity error */

#ifdef __cplusplus
}
#endif

#endif
