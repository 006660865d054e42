/* pins.h -- pin map of the ankle rig on an Arduino Mega2560 (ATmega2560, 16 MHz).
 *
 *  Function                       Mega pin  AVR pin  Notes
 *  -----------------------------  --------  -------  ---------------------------------------
 *  L298N ENA  (psi motor PWM)        5      PE3      OC3A, Timer3 (phase-correct 8-bit, ~490 Hz)
 *  L298N IN1  (psi direction)       22      PA0
 *  L298N IN2  (psi direction)       23      PA1
 *  L298N ENB  (theta motor PWM)      6      PH3      OC4A, Timer4 (phase-correct 8-bit, ~490 Hz)
 *  L298N IN3  (theta direction)     24      PA2
 *  L298N IN4  (theta direction)     25      PA3
 *  Encoder psi   A                   2      PE4      INT4  (Arduino "interrupt 0")
 *  Encoder psi   B                   3      PE5      INT5  (Arduino "interrupt 1")
 *  Encoder theta A                  21      PD0      INT0  (Arduino "interrupt 2", also SCL)
 *  Encoder theta B                  20      PD1      INT1  (Arduino "interrupt 3", also SDA)
 *  Encoder phi   A                  19      PD2      INT2  (Arduino "interrupt 4", also RX1)
 *  Encoder phi   B                  18      PD3      INT3  (Arduino "interrupt 5", also TX1)
 *  Patient stop button              30      PC7      normally closed to GND, INPUT_PULLUP:
 *                                                    closed = LOW = run, open/broken = HIGH = STOP
 *  Status LED                       13      PB7      on = enabled, blinking = fault
 *  Host link                      0/1       PE0/PE1  USART0 (USB), 250000 baud 8N1
 *  Current sense psi (L298N SENSE A) A0     PF0      ADC0: SENSE A -> 0.5 ohm to GND; 4.7 kOhm + 470 nF
 *  Current sense theta (SENSE B)     A1     PF1      ADC1: RC into the pin, 1 MOhm bleed (WIRING.md section 8)
 *
 * Encoders: gimbal encoders 360 pulses/rev on the gimbal shaft (after the 1:548 worm gear),
 * platform encoder 1024 pulses/rev; all decoded x4 in the INTn ISRs from PINE/PIND.
 * Direction convention: A leading B (A rises first) counts up. Motor: IN1=1, IN2=0 (IN3=1,
 * IN4=0) with positive duty must turn the gimbal towards increasing counts -- swap the motor
 * leads if it does not (a wrong sign is caught by the stall/limit checks).
 * Using INT0..INT3 gives up I2C (20/21) and Serial1 (18/19).
 */
#ifndef ANKLE_RIG_PINS_H
#define ANKLE_RIG_PINS_H

#define PIN_ENA      5
#define PIN_IN1     22
#define PIN_IN2     23
#define PIN_ENB      6
#define PIN_IN3     24
#define PIN_IN4     25

#define PIN_PSI_A    2
#define PIN_PSI_B    3
#define PIN_THETA_A 21
#define PIN_THETA_B 20
#define PIN_PHI_A   19
#define PIN_PHI_B   18

#define PIN_STOP    30
#define PIN_LED     13
#define PIN_SENSE_PSI   A0    /* ADC0, the ADC's interrupt reads it (ankle_rig.ino setupAdc), 2.56 V reference */
#define PIN_SENSE_THETA A1    /* ADC1 */

/* Direct register access used by the ISRs and the 1 kHz loop */
#define ENC_PSI_PIN    PINE   /* A = bit 4, B = bit 5 */
#define ENC_THETA_PIN  PIND   /* A = bit 0, B = bit 1 */
#define ENC_PHI_PIN    PIND   /* A = bit 2, B = bit 3 */
#define STOP_PINREG    PINC
#define STOP_BIT       7

/* PWM duty registers: the duty is OCRnA/255 while the COMnA1 bit of TCCRnA is set */
#define PWM_PSI_OCR    OCR3A
#define PWM_PSI_TCCR   TCCR3A
#define PWM_PSI_COM    COM3A1
#define PWM_THETA_OCR  OCR4A
#define PWM_THETA_TCCR TCCR4A
#define PWM_THETA_COM  COM4A1

#endif
