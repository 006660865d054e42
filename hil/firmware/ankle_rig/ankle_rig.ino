/* ankle_rig.ino -- firmware of the gyroscopic ankle rig (Arduino Mega2560 + L298N).
 *
 * Two worm-geared DC motors drive the outer (psi) and inner (theta) gimbals; three quadrature
 * encoders (psi, theta, passive platform yaw phi) are decoded x4 in external-interrupt ISRs.
 * A 1 kHz control loop (micros()-scheduled in loop()) interpolates the streamed setpoints, runs a
 * PID position controller per gimbal and enforces all safety checks itself:
 *   - setpoints outside the position limits, outside the session bounds (SET_BOUNDS) or faster
 *     than the velocity limit are refused; the interpolated command is limited in velocity and
 *     acceleration, to about the stream's own speed when catching up with a late stream, and
 *     brakes to stay inside the session bounds,
 *   - frames must carry the session token drawn at HELLO and strictly increasing sequence numbers
 *     (a second sender on the port is ignored); ZERO / CLEAR_FAULT only in the homing state,
 *   - communication watchdog (200 ms without a valid frame while enabled -> motors off, latched),
 *   - ESTOP command, patient stop button (normally closed), stall check, hard position limit,
 *     measured position outside the session bounds,
 *   - each motor's current (L298N SENSE -> RC -> A0/A1, sampled by the ADC's interrupt, filtered
 *     every tick): calibrated at ENABLE, limited to the session's current limit (the drive is capped),
 *     and held back that long -> the firmware backs the gimbal off slowly, then latches overload;
 *     a sense that saturates, reads nothing while driving or a current while off latches sense.
 * Host protocol: hil/PROTOCOL.md (COBS frames, CRC-16/XMODEM), parser in hilproto.c.
 * Serial output is never blocking: frames go to a software queue that is drained into the UART's
 * transmit ring as it has room (uart0.c, its own rings), so the loop keeps its rate.
 */
#include <Arduino.h>
#include <avr/interrupt.h>
#include <util/atomic.h>
#include "pins.h"
#include "config.h"
#include "hilproto.h"
#include "uart0.h"

/* ---------------- prototypes (no IDE-generated prototypes in this build) ---------------- */
static void setupEncoders(void);
static void setupMotors(void);
static void setMotor(uint8_t axis, int16_t duty);
static void controlTick(void);
static void handleFrame(const hp_msg_t *m);
static void handleSetpoint(const hp_msg_t *m);
static uint32_t newToken(void);
static void handleHello(const hp_msg_t *m);
static void handleSetBounds(const hp_msg_t *m);
static void sendAck(uint8_t type, uint32_t seq);
static void sendNack(uint8_t type, uint32_t seq, uint8_t code);
static void sendHelloReply(uint32_t seq, uint8_t ok);
static void sendStatus(uint32_t seq);
static void sendTelemetry(void);
static uint8_t queueFrame(uint8_t type, uint32_t seq, const uint8_t *body, uint8_t len);
static int32_t cdegToQ8(int32_t cd, int32_t cpr);
static void serviceTx(void);
static void serviceRx(void);
static void latchFault(uint16_t bits);
static void disableMotors(void);
static uint8_t stopButtonOpen(void);
static uint16_t rejectedTotal(void);
static void setupAdc(void);
static void startBackoff(uint8_t axis, const int32_t c[2]);

/* ---------------- fault bits (same values as ankle_ocp/faults.py; tests/test_twin_constants.py) ---------------- */
#define FAULT_WATCHDOG    0x0001
#define FAULT_ESTOP       0x0002
#define FAULT_STOP_BUTTON 0x0004
#define FAULT_STALL_PSI   0x0008
#define FAULT_STALL_THETA 0x0010
#define FAULT_LIMIT_PSI   0x0020
#define FAULT_LIMIT_THETA 0x0040
#define FAULT_ENCODER     0x0080
#define FAULT_BOUNDS_PSI  0x0100   /* measured psi outside the session bounds (+ tolerance) */
#define FAULT_BOUNDS_THETA 0x0200
#define FAULT_OVERLOAD_PSI 0x0400  /* the current limit held for OVERLOAD_MS: backed off, then latched */
#define FAULT_OVERLOAD_THETA 0x0800
#define FAULT_SENSE_PSI   0x1000   /* the psi current sense saturates, reads nothing while driving, or a current while off */
#define FAULT_SENSE_THETA 0x2000

/* ---------------- encoders ---------------- */
/* state = (A << 1) | B; forward (A leads): 0 -> 2 -> 3 -> 1 -> 0. 2 = impossible (lost edge). */
static const int8_t QDEC[16] = {
    /* old 0 */ 0, -1, +1, 2,
    /* old 1 */ +1, 0, 2, -1,
    /* old 2 */ -1, 2, 0, +1,
    /* old 3 */ 2, +1, -1, 0,
};
static volatile int32_t enc_count[3];
static volatile uint8_t enc_state[3];
static volatile uint8_t enc_errors[3];

static inline void encStep(uint8_t i, uint8_t s)
{
    int8_t d = QDEC[(enc_state[i] << 2) | s];
    enc_state[i] = s;
    if (d == 2) {
        if (enc_errors[i] != 255) enc_errors[i]++;
    } else {
        enc_count[i] += d;
    }
}
static inline uint8_t psiState(void)   { uint8_t p = ENC_PSI_PIN;   return ((p >> 3) & 2) | ((p >> 5) & 1); }
static inline uint8_t thetaState(void) { uint8_t p = ENC_THETA_PIN; return ((p << 1) & 2) | ((p >> 1) & 1); }
static inline uint8_t phiState(void)   { uint8_t p = ENC_PHI_PIN;   return ((p >> 1) & 2) | ((p >> 3) & 1); }

ISR(INT4_vect) { encStep(0, psiState()); }
ISR(INT5_vect, ISR_ALIASOF(INT4_vect));
ISR(INT0_vect) { encStep(1, thetaState()); }
ISR(INT1_vect, ISR_ALIASOF(INT0_vect));
ISR(INT2_vect) { encStep(2, phiState()); }
ISR(INT3_vect, ISR_ALIASOF(INT2_vect));

static void setupEncoders(void)
{
    pinMode(PIN_PSI_A, INPUT_PULLUP);
    pinMode(PIN_PSI_B, INPUT_PULLUP);
    pinMode(PIN_THETA_A, INPUT_PULLUP);
    pinMode(PIN_THETA_B, INPUT_PULLUP);
    pinMode(PIN_PHI_A, INPUT_PULLUP);
    pinMode(PIN_PHI_B, INPUT_PULLUP);
    enc_state[0] = psiState();
    enc_state[1] = thetaState();
    enc_state[2] = phiState();
    /* any logical change: ISCn1:0 = 01 */
    EICRA = _BV(ISC00) | _BV(ISC10) | _BV(ISC20) | _BV(ISC30);
    EICRB = (EICRB & ~(_BV(ISC41) | _BV(ISC51))) | _BV(ISC40) | _BV(ISC50);
    EIFR = 0x3F;
    EIMSK |= 0x3F;
}

/* ---------------- motors ---------------- */
static void setupMotors(void)
{
    pinMode(PIN_IN1, OUTPUT); pinMode(PIN_IN2, OUTPUT);
    pinMode(PIN_IN3, OUTPUT); pinMode(PIN_IN4, OUTPUT);
    digitalWrite(PIN_IN1, LOW); digitalWrite(PIN_IN2, LOW);
    digitalWrite(PIN_IN3, LOW); digitalWrite(PIN_IN4, LOW);
    pinMode(PIN_ENA, OUTPUT); pinMode(PIN_ENB, OUTPUT);
    /* Timers 3/4 are set to phase-correct 8-bit PWM by the core's init(); connect OCnA. */
    PWM_PSI_OCR = 0;
    PWM_THETA_OCR = 0;
    PWM_PSI_TCCR |= _BV(PWM_PSI_COM);
    PWM_THETA_TCCR |= _BV(PWM_THETA_COM);
}

static int16_t duty_out[2];

static void setMotor(uint8_t axis, int16_t duty)
{
    uint8_t mag;
    if (duty > DUTY_MAX) duty = DUTY_MAX;
    if (duty < -DUTY_MAX) duty = -DUTY_MAX;
    duty_out[axis] = duty;
    mag = (uint8_t)(duty < 0 ? -duty : duty);
    if (axis == 0) {
        /* IN1/IN2 = PA0/PA1 */
        PORTA = (PORTA & ~0x03) | (duty > 0 ? 0x01 : duty < 0 ? 0x02 : 0x00);
        PWM_PSI_OCR = mag;
    } else {
        PORTA = (PORTA & ~0x0C) | (duty > 0 ? 0x04 : duty < 0 ? 0x08 : 0x00);
        PWM_THETA_OCR = mag;
    }
}

/* ---------------- current sensing: A0 (psi), A1 (theta), alternately, interrupt-driven ---------------- */
static volatile uint16_t adc_sum[2];
static volatile uint8_t adc_n[2];
static volatile uint8_t adc_ch;

/* internal 2.56 V reference, prescaler 128 (125 kHz, 104 us a conversion): ~4.8 kHz per channel */
#define ADMUX_SENSE (_BV(REFS1) | _BV(REFS0))
ISR(ADC_vect)
{
    uint16_t v = ADC;
    uint8_t ch = adc_ch;
    if (adc_n[ch] < 8) { adc_sum[ch] += v; adc_n[ch]++; }
    ch ^= 1;
    adc_ch = ch;
    ADMUX = ADMUX_SENSE | ch;          /* the next conversion is on the other channel */
    ADCSRA |= _BV(ADSC);
}

static void setupAdc(void)
{
    ADCSRB &= ~_BV(MUX5);
    DIDR0 |= 0x03;                     /* no digital input buffers on A0/A1 */
    adc_ch = 0;
    ADMUX = ADMUX_SENSE;
    ADCSRA = _BV(ADEN) | _BV(ADIE) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0) | _BV(ADSC);
}

/* ---------------- state ---------------- */
static hp_parser_t parser;
static uint16_t fault;            /* latched fault bits */
static uint8_t enabled;
static uint8_t hello_ok;
static uint16_t nack_count, refused_count;
static uint16_t rx_quiet_ms;      /* ms since the last valid frame */
static uint32_t loop_count;
static uint32_t tele_seq;

/* session (protocol 2): token + last accepted seq, homing state, per-session gimbal bounds */
static hp_session_t session;
static uint32_t session_no;       /* number of sessions since reset: the tag of device frames */
static uint32_t entropy;          /* timer / ADC noise, mixed at every received frame */
static uint16_t jitter;           /* every byte's arrival (timer 0) folded in cheaply: see serviceRx */
static uint8_t homing;
static uint8_t bounds_set;
static uint8_t zeroed;            /* a ZERO was accepted since reset: the counts are not the power-up ones */
static int32_t bnd_q8[2][2];      /* [axis][0 = min, 1 = max], counts x 256 */
static uint16_t ilim_ma[2];       /* this session's current limits (SET_BOUNDS), mA */
/* back-off after an overload: that gimbal's reference reverses slowly, the other's holds */
static int8_t bo_axis = -1;       /* -1: not backing off */
static int8_t bo_dir;             /* the direction the motor pushed the load (its duty's sign) */
static int32_t bo_ref_q8[2];
static int32_t bo_c0;             /* the measured count where it started */
static uint16_t bo_ms;
static uint16_t bad_token_count, stale_seq_count, hello_busy_count;
static uint16_t max_tick_us;      /* longest control tick since reset (STATUS) */
static uint32_t tick_sum_us;      /* ticks' time over the current window of 1024 ticks ... */
static uint16_t tick_n;
static uint16_t mean_tick_us;     /* ... and the mean of the last full window (STATUS) */
static uint16_t tele_period_ms = 1000 / TELEMETRY_RATE_HZ;
static uint16_t tele_timer;
static uint8_t tele_due;

typedef struct {
    int32_t cmd_q16;        /* commanded position, counts x 65536 */
    int32_t vel_q16;        /* commanded velocity, counts x 65536 per control tick */
    int32_t ref_prev_q8;    /* interpolated reference at the previous tick */
    int32_t ramp_start_q8;  /* reference ramp (counts x 256) */
    int32_t target_q8;      /* latest accepted setpoint */
    uint16_t ramp_len, ramp_k;
    int32_t ramp_ref;       /* reference on the ramp: start + trunc((target - start) k / len), */
    int32_t ramp_q, ramp_r, ramp_acc;   /* kept incrementally (no 64-bit division per tick) */
    hp_pid_t pid;           /* the servo's velocity filter and integral (hp_pid_step) */
    int32_t last_count;
    int32_t stall_ref;
    uint16_t stall_ms;
    hp_current_t cur;       /* current sensing and limiter (hp_current_step) */
    int16_t demand;         /* the PID's demand of the last tick, before the current cap */
    int32_t vcap_q16;       /* the command's speed cap from the stream's own speed (hp_catchup_cap) */
} axis_t;
static axis_t ax[2];

static uint8_t stopButtonOpen(void) { return (STOP_PINREG >> STOP_BIT) & 1; }

static void disableMotors(void)
{
    setMotor(0, 0);
    setMotor(1, 0);
    enabled = 0;
    bo_axis = -1;
    ax[0].demand = ax[1].demand = 0;
}

static void latchFault(uint16_t bits)
{
    fault |= bits;
    disableMotors();
}

/* centi-degrees -> counts x 256 = cd * cpr * 256 / 36000, rounded half away from zero; computed
 * as (cd * cpr * 32 +- 2250) / 4500 (the same quotient, in 32 bits: |cd| <= 18000, cpr <= 3600) */
static int32_t cdegToQ8(int32_t cd, int32_t cpr)
{
    int32_t num = cd * cpr * 32;
    return (num >= 0 ? num + 2250 : num - 2250) / 4500;
}

static uint16_t rejectedTotal(void)
{
    return (uint16_t)(parser.cnt.bad_cobs + parser.cnt.truncated + parser.cnt.bad_crc +
                      parser.cnt.unknown_type + parser.cnt.bad_length + parser.cnt.oversize);
}

/* ---------------- 1 kHz control tick ---------------- */
static void startBackoff(uint8_t axis, const int32_t c[2])
{
    uint8_t j = axis ^ 1;
    bo_axis = (int8_t)axis;
    /* the way the servo pushed: its demand (the duty itself may be capped to 0 by then) */
    bo_dir = (ax[axis].demand ? ax[axis].demand : duty_out[axis]) >= 0 ? 1 : -1;
    axis_t *a = &ax[axis];
    /* stop pushing: the command where the gimbal is (it ran ahead into the load), then reverse */
    a->cmd_q16 = c[axis] * 65536L;
    a->vel_q16 = 0;
    a->pid.integ = 0;
    a->ref_prev_q8 = bo_ref_q8[axis] = c[axis] * 256L;
    /* the other gimbal stops where it is (its command ran ahead of it, into the foot too) */
    ax[j].cmd_q16 = c[j] * 65536L;
    ax[j].vel_q16 = 0;
    ax[j].pid.integ = 0;
    ax[j].ref_prev_q8 = bo_ref_q8[j] = c[j] * 256L;
    bo_c0 = c[axis];
    bo_ms = 0;
    a->cur.cap = a->cur.lim = a->cur.brk = DUTY_MAX;   /* the reverse drive is not held back by the forward overload */
    a->cur.over_ms = 0;
}

static void controlTick(void)
{
    int32_t c[2];
    uint16_t rs[2];
    uint8_t rn[2];
    uint8_t i, ev[2];
    loop_count++;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        c[0] = enc_count[0];
        c[1] = enc_count[1];
        for (i = 0; i < 2; i++) { rs[i] = adc_sum[i]; rn[i] = adc_n[i]; adc_sum[i] = 0; adc_n[i] = 0; }
    }
    for (i = 0; i < 2; i++) {          /* current sensing: the samples taken during the last tick */
        int32_t lag = ax[i].cmd_q16 - c[i] * 65536L;   /* how far from its command, counts */
        if (lag < 0) lag = -lag;
        lag >>= 16;
        ev[i] = hp_current_step(&ax[i].cur, rs[i], rn[i], duty_out[i], ax[i].demand, c[i] == ax[i].last_count,
                                enabled, ilim_ma[i], ax[i].vel_q16, lag > 65535L ? 65535U : (uint16_t)lag);
    }

    /* safety checks, host independent */
    if (stopButtonOpen()) latchFault(FAULT_STOP_BUTTON);
    if (rx_quiet_ms < 60000) rx_quiet_ms++;
    /* (the back-off is the firmware's own bounded motion: it does not wait for the host) */
    if (enabled && bo_axis < 0 && rx_quiet_ms > WATCHDOG_MS) latchFault(FAULT_WATCHDOG);
    if (enabled && (c[0] > HARD_LIMIT_COUNTS || c[0] < -HARD_LIMIT_COUNTS)) latchFault(FAULT_LIMIT_PSI);
    if (enabled && (c[1] > HARD_LIMIT_COUNTS || c[1] < -HARD_LIMIT_COUNTS)) latchFault(FAULT_LIMIT_THETA);
    if (enabled && (enc_errors[0] || enc_errors[1])) latchFault(FAULT_ENCODER);
    if (enabled && bounds_set) {
        for (i = 0; i < 2; i++) {
            int32_t q = c[i] * 256L;
            if (q > bnd_q8[i][1] + BOUNDS_TOL_COUNTS * 256L || q < bnd_q8[i][0] - BOUNDS_TOL_COUNTS * 256L)
                latchFault(i == 0 ? FAULT_BOUNDS_PSI : FAULT_BOUNDS_THETA);
        }
    }
    if (enabled) {
        for (i = 0; i < 2; i++)
            if (ev[i] & HP_I_SENSE) latchFault(i == 0 ? FAULT_SENSE_PSI : FAULT_SENSE_THETA);
    }
    if (enabled && bo_axis < 0) {
        for (i = 0; i < 2; i++)
            if (ev[i] & HP_I_TRIP) { startBackoff(i, c); break; }
    } else if (enabled) {              /* backing off: done once moved back far enough and under the limit */
        int32_t back = (c[bo_axis] - bo_c0) * -bo_dir;
        if (++bo_ms >= BACKOFF_MAX_MS || (back >= BACKOFF_MIN_COUNTS && !(ev[bo_axis] & HP_I_OVER)))
            latchFault(bo_axis == 0 ? FAULT_OVERLOAD_PSI : FAULT_OVERLOAD_THETA);
    }

    for (i = 0; i < 2; i++) {
        axis_t *a = &ax[i];
        hp_pid_velocity(&a->pid, c[i] - a->last_count);
        a->last_count = c[i];
        if (!enabled) {
            a->pid.integ = 0;
            a->stall_ms = 0;
            a->stall_ref = c[i];
            continue;
        }
        /* reference: linear interpolation of the streamed setpoints (backing off: the firmware's own) */
        int32_t ref = a->target_q8;
        if (bo_axis >= 0) {
            if (bo_axis == (int8_t)i) bo_ref_q8[i] -= bo_dir * (int32_t)(BACKOFF_COUNTS_S * 256L / CONTROL_RATE_HZ);
            ref = bo_ref_q8[i];
        } else if (a->ramp_k < a->ramp_len) {
            a->ramp_k++;
            a->ramp_ref += a->ramp_q;
            a->ramp_acc += a->ramp_r;
            if (a->ramp_acc >= (int32_t)a->ramp_len) { a->ramp_ref++; a->ramp_acc -= a->ramp_len; }
            else if (a->ramp_acc <= -(int32_t)a->ramp_len) { a->ramp_ref--; a->ramp_acc += a->ramp_len; }
            ref = a->ramp_ref;
        }
        /* command: follows the reference with |v| <= VMAX, |a| <= AMAX, inside the session
         * bounds (hp_command_step in hilproto.c; hil/sim_rig.py command_step, bit for bit) */
        hp_command_step(&a->cmd_q16, &a->vel_q16, ref, a->ref_prev_q8, bnd_q8[i][0], bnd_q8[i][1],
                        bo_axis >= 0 ? hp_vmax_q16() : a->vcap_q16);   /* (the back-off is the firmware's own) */
        a->ref_prev_q8 = ref;

        /* PID with feed-forward, output limit and conditional-integration anti-windup */
        int32_t e = a->cmd_q16 - c[i] * 65536L;
        if (a->vel_q16 == 0 && a->cmd_q16 == ref * 256L && a->ramp_k >= a->ramp_len && bo_axis < 0 &&
            e <= (int32_t)(IN_POSITION_COUNTS * 65536.0f) && e >= -(int32_t)(IN_POSITION_COUNTS * 65536.0f)) {
            /* at rest and within half a count: the worm gear holds the load unpowered, so drive
             * nothing (no integrator hunting between two encoder counts) */
            a->pid.integ = 0;
            a->stall_ms = 0;
            a->stall_ref = c[i];
            a->demand = 0;
            setMotor(i, 0);
            continue;
        }
        /* the servo; its anti-windup limit is the current limiter's cap (DUTY_MAX unless it holds back) */
        a->demand = hp_pid_step(&a->pid, e, a->vel_q16, a->cur.cap);
        int16_t d = a->demand;
        if (d > a->cur.cap) d = a->cur.cap;
        if (d < -a->cur.cap) d = -a->cur.cap;

        /* stall: (near) full drive and no encoder motion */
        if ((d >= STALL_DUTY || d <= -STALL_DUTY) && c[i] == a->stall_ref) {
            if (++a->stall_ms >= STALL_MS) {
                latchFault(i == 0 ? FAULT_STALL_PSI : FAULT_STALL_THETA);
                continue;
            }
        } else {
            a->stall_ms = 0;
            a->stall_ref = c[i];
        }
        setMotor(i, d);
    }
    if (!enabled) {
        setMotor(0, 0);
        setMotor(1, 0);
    }

    if (++tele_timer >= tele_period_ms) {
        tele_timer = 0;
        tele_due = 1;
    }
    /* LED: on while enabled, 2 Hz blink on fault */
    digitalWrite(PIN_LED, enabled ? HIGH : (fault && (loop_count & 256)) ? HIGH : LOW);
}

/* ---------------- transmit queue ---------------- */
#define TXQ_SIZE 256
static uint8_t txq[TXQ_SIZE];
static uint16_t txq_head, txq_tail;   /* head = write, tail = read */

static uint16_t txqFree(void) { return (uint16_t)(TXQ_SIZE - 1 - ((txq_head - txq_tail) & (TXQ_SIZE - 1))); }

static uint8_t queueFrame(uint8_t type, uint32_t seq, const uint8_t *body, uint8_t len)
{
    uint8_t out[HP_MAX_ENCODED + 2];
    uint8_t n = hp_encode(type, seq, session_no, body, len, out, sizeof(out));
    uint8_t i;
    if (n == 0 || txqFree() < n) return 0;
    for (i = 0; i < n; i++) {
        txq[txq_head] = out[i];
        txq_head = (txq_head + 1) & (TXQ_SIZE - 1);
    }
    return 1;
}

static void serviceTx(void)
{
    uint8_t room = uart0_room();
    while (room-- > 0 && txq_tail != txq_head) {
        uart0_write(txq[txq_tail]);
        txq_tail = (txq_tail + 1) & (TXQ_SIZE - 1);
    }
}

static void sendAck(uint8_t type, uint32_t seq)
{
    queueFrame(HP_ACK, seq, &type, 1);
}

static void sendNack(uint8_t type, uint32_t seq, uint8_t code)
{
    uint8_t b[2] = {type, code};
    nack_count++;
    queueFrame(HP_NACK, seq, b, 2);
}

static void sendHelloReply(uint32_t seq, uint8_t ok)
{
    uint8_t b[HP_HELLO_REPLY_LEN];
    b[0] = HP_PROTOCOL_VERSION;
    b[1] = FW_VERSION_MAJOR; b[2] = FW_VERSION_MINOR; b[3] = FW_VERSION_PATCH;
    b[4] = ok;
    hp_put_u16(b + 5, CPR_PSI);
    hp_put_u16(b + 7, CPR_THETA);
    hp_put_u16(b + 9, CPR_PHI);
    hp_put_u16(b + 11, CONTROL_RATE_HZ);
    hp_put_u16(b + 13, SETPOINT_RATE_HZ);
    hp_put_u16(b + 15, (uint16_t)(int16_t)LIMIT_MIN_COUNTS);
    hp_put_u16(b + 17, (uint16_t)(int16_t)LIMIT_MAX_COUNTS);
    hp_put_u16(b + 19, (uint16_t)(int16_t)LIMIT_MIN_COUNTS);
    hp_put_u16(b + 21, (uint16_t)(int16_t)LIMIT_MAX_COUNTS);
    hp_put_u16(b + 23, VMAX_COUNTS_S);
    hp_put_u16(b + 25, VMAX_COUNTS_S);
    hp_put_u16(b + 27, (uint16_t)(1000 / tele_period_ms));
    hp_put_u32(b + 29, ok ? session.token : 0);
    hp_put_u16(b + 33, AMAX_COUNTS_S2);
    hp_put_u16(b + 35, AMAX_COUNTS_S2);
    hp_put_u16(b + 37, CURRENT_CEILING_MA);
    queueFrame(HP_HELLO_REPLY, seq, b, sizeof(b));
}

static void sendStatus(uint32_t seq)
{
    uint8_t b[HP_STATUS_LEN];
    hp_put_u16(b + 0, parser.cnt.frames_ok);
    hp_put_u16(b + 2, parser.cnt.bad_cobs);
    hp_put_u16(b + 4, parser.cnt.truncated);
    hp_put_u16(b + 6, parser.cnt.bad_crc);
    hp_put_u16(b + 8, parser.cnt.unknown_type);
    hp_put_u16(b + 10, parser.cnt.bad_length);
    hp_put_u16(b + 12, parser.cnt.oversize);
    hp_put_u16(b + 14, nack_count);
    hp_put_u16(b + 16, refused_count);
    hp_put_u16(b + 18, fault);
    hp_put_u16(b + 20, bad_token_count);
    hp_put_u16(b + 22, stale_seq_count);
    hp_put_u16(b + 24, hello_busy_count);
    hp_put_u16(b + 26, max_tick_us);
    hp_put_u16(b + 28, mean_tick_us);
    queueFrame(HP_STATUS, seq, b, sizeof(b));
}

static void sendTelemetry(void)
{
    uint8_t b[HP_TELEMETRY_LEN];
    int32_t c0, c1, c2;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        c0 = enc_count[0]; c1 = enc_count[1]; c2 = enc_count[2];
    }
    hp_put_u32(b + 0, millis());
    hp_put_u32(b + 4, loop_count);
    hp_put_u32(b + 8, (uint32_t)c0);
    hp_put_u32(b + 12, (uint32_t)c1);
    hp_put_u32(b + 16, (uint32_t)c2);
    hp_put_u32(b + 20, (uint32_t)(enabled ? ax[0].cmd_q16 : c0 * 65536L));
    hp_put_u32(b + 24, (uint32_t)(enabled ? ax[1].cmd_q16 : c1 * 65536L));
    hp_put_u16(b + 28, (uint16_t)duty_out[0]);
    hp_put_u16(b + 30, (uint16_t)duty_out[1]);
    hp_put_u16(b + 32, fault);
    b[34] = (enabled ? 1 : 0) | (stopButtonOpen() ? 2 : 0) | (hello_ok ? 4 : 0) |
            (bounds_set ? 8 : 0) | (homing ? 16 : 0) | (zeroed ? 32 : 0) | (bo_axis >= 0 ? 64 : 0);
    hp_put_u16(b + 35, rejectedTotal());
    hp_put_u16(b + 37, (uint16_t)(bad_token_count + stale_seq_count + hello_busy_count));
    hp_put_u16(b + 39, hp_current_ma(&ax[0].cur));
    hp_put_u16(b + 41, hp_current_ma(&ax[1].cur));
    if (queueFrame(HP_TELEMETRY, tele_seq, b, sizeof(b)))
        tele_seq++;
}

/* ---------------- commands ---------------- */
static void handleSetpoint(const hp_msg_t *m)
{
    int32_t cd[2];
    uint16_t dur;
    int32_t tq[2];
    uint8_t i;
    cd[0] = (int32_t)hp_get_u32(m->body);
    cd[1] = (int32_t)hp_get_u32(m->body + 4);
    dur = hp_get_u16(m->body + 8);
    if (fault) { refused_count++; sendNack(m->type, m->seq, HP_NACK_FAULT); return; }
    if (!enabled) { refused_count++; sendNack(m->type, m->seq, HP_NACK_NOT_ENABLED); return; }
    if (bo_axis >= 0) { refused_count++; sendNack(m->type, m->seq, HP_NACK_BACKOFF); return; }
    if (dur == 0) dur = 1000 / SETPOINT_RATE_HZ;
    if (dur > SETPOINT_MAX_MS) { refused_count++; sendNack(m->type, m->seq, HP_NACK_BAD_VALUE); return; }
    for (i = 0; i < 2; i++) {
        const int32_t cpr = i == 0 ? CPR_PSI : CPR_THETA;
        if (cd[i] > MAX_ABS_CDEG || cd[i] < -MAX_ABS_CDEG) { refused_count++; sendNack(m->type, m->seq, HP_NACK_LIMIT); return; }
        /* counts x 256 = cdeg * cpr * 256 / 36000, rounded */
        tq[i] = cdegToQ8(cd[i], cpr);
        if (tq[i] > LIMIT_MAX_COUNTS * 256L || tq[i] < LIMIT_MIN_COUNTS * 256L ||
            tq[i] > bnd_q8[i][1] || tq[i] < bnd_q8[i][0]) {     /* compiled limits, session bounds */
            refused_count++; sendNack(m->type, m->seq, HP_NACK_LIMIT); return;
        }
        int32_t stepq = tq[i] - ax[i].target_q8;
        if (stepq < 0) stepq = -stepq;
        /* allowed = vmax * 256 * dur / 1000, plus 1/256 count for rounding */
        if ((uint32_t)stepq * 1000UL > (uint32_t)VMAX_COUNTS_S * 256UL * dur + 1000UL) {  /* < 2^32 */
            refused_count++; sendNack(m->type, m->seq, HP_NACK_VELOCITY); return;
        }
    }
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {  /* (the tick runs in loop(), this is belt and braces) */
        for (i = 0; i < 2; i++) {
            int32_t d = tq[i] - ax[i].ref_prev_q8;
            ax[i].ramp_start_q8 = ax[i].ramp_ref = ax[i].ref_prev_q8;   /* the reference goes on from where it is */
            ax[i].vcap_q16 = hp_catchup_cap(tq[i] - ax[i].target_q8, dur);   /* the stream's own speed */
            ax[i].target_q8 = tq[i];
            ax[i].ramp_len = dur;
            ax[i].ramp_k = 0;
            ax[i].ramp_q = d / (int32_t)dur;         /* C division truncates: as the closed form */
            ax[i].ramp_r = d - ax[i].ramp_q * (int32_t)dur;
            ax[i].ramp_acc = 0;
        }
    }
    sendAck(m->type, m->seq);
}

static uint32_t newToken(void)
{
    uint32_t t;
    entropy = hp_mix32(entropy, micros());
    entropy = hp_mix32(entropy, ((uint32_t)TCNT1 << 16) ^ ((uint32_t)TCNT0 << 8) ^ session_no);
    t = hp_mix32(entropy, loop_count);
    return t ? t : 1;                  /* 0 means "no session" */
}

/* HELLO: starts a session (new token, bounds cleared, homing off) unless the motors are enabled:
 * a running session is never taken over (the frame is ignored and counted). */
static void handleHello(const hp_msg_t *m)
{
    if (enabled) { hello_busy_count++; return; }
    hello_ok = (m->body[0] == HP_PROTOCOL_VERSION);
    homing = 0;
    bounds_set = 0;
    for (uint8_t i = 0; i < 2; i++) { bnd_q8[i][0] = bnd_q8[i][1] = 0; ilim_ma[i] = 0; }
    if (hello_ok) {
        session_no++;
        hp_session_start(&session, newToken(), m->seq);
    } else {
        hp_session_end(&session);    /* frames of the old session are refused from now on */
    }
    rx_quiet_ms = 0;
    sendHelloReply(m->seq, hello_ok);
}

static void handleSetBounds(const hp_msg_t *m)
{
    int32_t cd[4], q[4];
    uint16_t lim[2];
    uint8_t i;
    if (enabled) { sendNack(m->type, m->seq, HP_NACK_BUSY); return; }
    if (bounds_set) { sendNack(m->type, m->seq, HP_NACK_BOUNDS_SET); return; }
    for (i = 0; i < 4; i++) {
        cd[i] = (int32_t)hp_get_u32(m->body + 4 * i);
        if (cd[i] > MAX_ABS_CDEG || cd[i] < -MAX_ABS_CDEG) { sendNack(m->type, m->seq, HP_NACK_LIMIT); return; }
        q[i] = cdegToQ8(cd[i], i < 2 ? CPR_PSI : CPR_THETA);
    }
    if (cd[0] > cd[1] || cd[2] > cd[3]) { sendNack(m->type, m->seq, HP_NACK_BAD_VALUE); return; }
    for (i = 0; i < 2; i++) {          /* the session's current limits: positive, never above the ceiling */
        lim[i] = hp_get_u16(m->body + 16 + 2 * i);
        if (lim[i] == 0) { sendNack(m->type, m->seq, HP_NACK_BAD_VALUE); return; }
        if (lim[i] > CURRENT_CEILING_MA) { sendNack(m->type, m->seq, HP_NACK_LIMIT); return; }
    }
    for (i = 0; i < 4; i++)            /* never wider than the compiled position limits */
        if (q[i] < LIMIT_MIN_COUNTS * 256L || q[i] > LIMIT_MAX_COUNTS * 256L) {
            sendNack(m->type, m->seq, HP_NACK_LIMIT); return;
        }
    bnd_q8[0][0] = q[0]; bnd_q8[0][1] = q[1];
    bnd_q8[1][0] = q[2]; bnd_q8[1][1] = q[3];
    ilim_ma[0] = lim[0]; ilim_ma[1] = lim[1];
    bounds_set = 1;
    sendAck(m->type, m->seq);
}

static void handleFrame(const hp_msg_t *m)
{
    uint8_t i;
    int sc;
    if (m->type == HP_HELLO) { handleHello(m); return; }
    sc = hp_session_check(&session, m);
    if (m->type == HP_ESTOP)
        latchFault(FAULT_ESTOP);       /* a stop is carried out whoever sends it */
    if (sc != HP_S_OK) {               /* not this session's: ignored, counted, not answered, */
        if (sc == HP_S_BAD_TOKEN) bad_token_count++;   /* does not feed the watchdog */
        else stale_seq_count++;
        return;
    }
    rx_quiet_ms = 0;
    switch (m->type) {
    case HP_ENABLE:
        if (!hello_ok) { sendNack(m->type, m->seq, HP_NACK_NO_HELLO); break; }
        if (homing) { sendNack(m->type, m->seq, HP_NACK_HOMING); break; }
        if (!bounds_set) { sendNack(m->type, m->seq, HP_NACK_NO_BOUNDS); break; }
        if (stopButtonOpen()) { latchFault(FAULT_STOP_BUTTON); sendNack(m->type, m->seq, HP_NACK_BUTTON_OPEN); break; }
        if (fault) { sendNack(m->type, m->seq, HP_NACK_FAULT); break; }
        if (!enabled) {
            int32_t c[2];
            ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { c[0] = enc_count[0]; c[1] = enc_count[1]; }
            for (i = 0; i < 2; i++)    /* the gimbals must be inside the session bounds */
                if (c[i] * 256L < bnd_q8[i][0] || c[i] * 256L > bnd_q8[i][1]) break;
            if (i < 2) { sendNack(m->type, m->seq, HP_NACK_LIMIT); break; }
            /* the current sense's offset at rest (motors off, gimbals still): in range, or refused */
            if (hp_current_calibrate(&ax[0].cur) || hp_current_calibrate(&ax[1].cur)) {
                sendNack(m->type, m->seq, HP_NACK_SENSE); break;
            }
            ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
                for (i = 0; i < 2; i++) {
                    ax[i].cmd_q16 = c[i] * 65536L;
                    ax[i].vel_q16 = 0;
                    ax[i].target_q8 = ax[i].ramp_start_q8 = ax[i].ref_prev_q8 = c[i] * 256L;
                    ax[i].ramp_len = ax[i].ramp_k = 0;
                    ax[i].vcap_q16 = hp_catchup_cap(0, 1);
                    ax[i].pid.integ = 0;
                    ax[i].stall_ms = 0;
                    ax[i].stall_ref = c[i];
                    ax[i].demand = 0;
                }
                enc_errors[0] = enc_errors[1] = 0;
            }
            enabled = 1;
        }
        sendAck(m->type, m->seq);
        break;
    case HP_DISABLE:
        disableMotors();
        sendAck(m->type, m->seq);
        break;
    case HP_HOME_BEGIN:
        if (enabled) { sendNack(m->type, m->seq, HP_NACK_BUSY); break; }
        homing = 1;
        sendAck(m->type, m->seq);
        break;
    case HP_HOME_END:
        homing = 0;
        sendAck(m->type, m->seq);
        break;
    case HP_ZERO:
        if (enabled) { sendNack(m->type, m->seq, HP_NACK_BUSY); break; }
        if (!homing) { sendNack(m->type, m->seq, HP_NACK_NOT_HOMING); break; }
        /* the session bounds are positions in the frame of this zero: no re-zero under them */
        if (bounds_set) { sendNack(m->type, m->seq, HP_NACK_BOUNDS_SET); break; }
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
            enc_count[0] = enc_count[1] = enc_count[2] = 0;
            for (i = 0; i < 2; i++) ax[i].last_count = ax[i].stall_ref = 0;
        }
        zeroed = 1;                    /* cleared only by a reset (the host detects a reset by it) */
        sendAck(m->type, m->seq);
        break;
    case HP_SETPOINT:
        handleSetpoint(m);
        break;
    case HP_SET_BOUNDS:
        handleSetBounds(m);
        break;
    case HP_ESTOP:
        sendAck(m->type, m->seq);      /* (latched above) */
        break;
    case HP_CLEAR_FAULT:
        if (!homing) { sendNack(m->type, m->seq, HP_NACK_NOT_HOMING); break; }
        if (stopButtonOpen()) { fault |= FAULT_STOP_BUTTON; sendNack(m->type, m->seq, HP_NACK_BUTTON_OPEN); break; }
        fault = 0;
        enc_errors[0] = enc_errors[1] = enc_errors[2] = 0;
        sendAck(m->type, m->seq);
        break;
    case HP_SET_TELEMETRY_RATE: {
        uint16_t hz = hp_get_u16(m->body);
        if (hz < TELEMETRY_MIN_HZ || hz > TELEMETRY_MAX_HZ) { sendNack(m->type, m->seq, HP_NACK_BAD_VALUE); break; }
        tele_period_ms = (uint16_t)(1000 / hz);
        sendAck(m->type, m->seq);
        break;
    }
    case HP_HEARTBEAT:
        sendAck(m->type, m->seq);
        break;
    case HP_GET_STATUS:
        sendStatus(m->seq);
        break;
    default:
        sendNack(m->type, m->seq, HP_NACK_UNKNOWN_TYPE);
        break;
    }
}

static void serviceRx(void)
{
    hp_msg_t m;
    uint8_t reason;
    uint8_t n = 0;
    /* bounded work per call so the 1 kHz tick is never starved */
    while (n++ < 32 && uart0_available() > 0) {
        uint8_t byte = uart0_read();
        int r;
        /* arrival jitter: a 16-bit fold per byte, one 32-bit mix per frame (a mix per byte cost
         * the time to read the line at 250 kbaud: bursts overflowed the receive ring, H59) */
        jitter = (uint16_t)((jitter << 3) | (jitter >> 13)) ^ (uint16_t)(((uint16_t)byte << 8) | TCNT0);
        if (byte == 0) entropy = hp_mix32(entropy, micros() ^ ((uint32_t)jitter << 16));
        r = hp_feed(&parser, byte, &m, &reason);
        if (r == HP_FRAME) {
            handleFrame(&m);
        } else if (r == HP_REJECT && reason == HP_R_UNKNOWN_TYPE) {
            /* CRC was valid: answered only if it is this session's (token, fresh seq) */
            int sc = hp_session_check(&session, &m);
            if (sc == HP_S_OK) sendNack(m.type, m.seq, HP_NACK_UNKNOWN_TYPE);
            else if (sc == HP_S_BAD_TOKEN) bad_token_count++;
            else stale_seq_count++;
        }
    }
}

/* ---------------- Arduino entry points ---------------- */
static uint32_t next_tick_us;

void setup()
{
    disableMotors();
    setupMotors();
    pinMode(PIN_STOP, INPUT_PULLUP);
    pinMode(PIN_LED, OUTPUT);
    hp_parser_init(&parser);
    hp_session_end(&session);
    {   /* seed of the session tokens: a floating analog input (noise) and the timers */
        uint8_t k;
        for (k = 0; k < 8; k++)
            entropy = hp_mix32(entropy, ((uint32_t)analogRead(A15) << 16) ^ micros() ^ TCNT0);
    }
    setupEncoders();
    for (uint8_t i = 0; i < 2; i++) hp_current_init(&ax[i].cur);
    setupAdc();
    uart0_begin(HOST_BAUD);
    next_tick_us = micros();
}

void loop()
{
    uint32_t now = micros();
    if ((int32_t)(now - next_tick_us) >= 0) {
        next_tick_us += 1000000UL / CONTROL_RATE_HZ;
        if ((int32_t)(now - next_tick_us) > 5000) next_tick_us = now;  /* fell far behind */
        controlTick();
        now = micros() - now;
        if (now > max_tick_us) max_tick_us = (uint16_t)(now > 65535UL ? 65535UL : now);
        tick_sum_us += now;
        if (++tick_n >= 1024) { mean_tick_us = (uint16_t)(tick_sum_us >> 10); tick_sum_us = 0; tick_n = 0; }
    }
    serviceRx();
    if (tele_due) {
        tele_due = 0;
        sendTelemetry();
    }
    serviceTx();
}
