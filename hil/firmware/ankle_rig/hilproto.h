/* hilproto.h -- wire protocol of the ankle rig (see hil/PROTOCOL.md).
 *
 * Plain C99, no Arduino dependency: compiled into the sketch with avr-gcc and natively with gcc
 * for the host-side parser test (hil/firmware/test/test_parser.c).
 *
 * Frame on the wire:  COBS(payload) 0x00
 * payload          :  type(u8) seq(u32) tag(u32) body[...] crc16_hi crc16_lo   (protocol 2)
 * CRC-16/XMODEM (poly 0x1021, init 0, no reflection, check("123456789") = 0x31C3) over
 * type, seq, tag and body; appended high byte first. seq, tag and the multi-byte body fields
 * are little-endian. tag = the session token (host -> device; 0 in HELLO) or the session number
 * (device -> host). The session checks (token, strictly increasing seq) are hp_session_check().
 */
#ifndef HILPROTO_H
#define HILPROTO_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define HP_PROTOCOL_VERSION 3

/* Longest encoded frame (without the 0x00 delimiter) the receiver accepts; longer = oversize. */
#define HP_MAX_ENCODED 64
/* Longest decoded payload (type + seq + tag + body + crc). */
#define HP_MAX_PAYLOAD (HP_MAX_ENCODED - 1)
#define HP_HDR_LEN 9                       /* type u8, seq u32, tag u32 */
#define HP_MIN_PAYLOAD (HP_HDR_LEN + 2)    /* header + crc */
#define HP_MAX_BODY (HP_MAX_PAYLOAD - HP_MIN_PAYLOAD)

/* Host -> device message types */
#define HP_HELLO              0x01  /* u8 host_protocol_version */
#define HP_ENABLE             0x02
#define HP_DISABLE            0x03
#define HP_ZERO               0x04
#define HP_SETPOINT           0x05  /* i32 psi_cdeg, i32 theta_cdeg, u16 duration_ms */
#define HP_ESTOP              0x06
#define HP_CLEAR_FAULT        0x07
#define HP_SET_TELEMETRY_RATE 0x08  /* u16 hz */
#define HP_HEARTBEAT          0x09
#define HP_GET_STATUS         0x0A
#define HP_SET_BOUNDS         0x0B  /* i32 psi_min, psi_max, theta_min, theta_max (cdeg),
                                       u16 current_limit_psi, current_limit_theta (mA) */
#define HP_HOME_BEGIN         0x0C  /* enter the homing state (disabled only) */
#define HP_HOME_END           0x0D  /* leave it */

/* Device -> host message types */
#define HP_HELLO_REPLY        0x81
#define HP_ACK                0x82  /* u8 acked_type */
#define HP_NACK               0x83  /* u8 acked_type, u8 code */
#define HP_TELEMETRY          0x84
#define HP_STATUS             0x85

#define HP_HELLO_REPLY_LEN 39
#define HP_TELEMETRY_LEN   43
#define HP_STATUS_LEN      30

/* NACK codes */
#define HP_NACK_BAD_LENGTH    1   /* (not sent: length errors are counted, see below) */
#define HP_NACK_LIMIT         2   /* setpoint outside the position limits */
#define HP_NACK_VELOCITY      3   /* setpoint step faster than the velocity limit */
#define HP_NACK_FAULT         4   /* a fault is latched */
#define HP_NACK_NOT_ENABLED   5   /* setpoint while motors disabled */
#define HP_NACK_BUTTON_OPEN   6   /* clear_fault / enable while the stop button is open */
#define HP_NACK_BAD_VALUE     7   /* argument out of range */
#define HP_NACK_BUSY          8   /* not allowed while enabled (ZERO, SET_BOUNDS, HOME_BEGIN) */
#define HP_NACK_NO_HELLO      9   /* enable before a HELLO with a matching version */
#define HP_NACK_UNKNOWN_TYPE 10   /* valid frame, unknown message type */
#define HP_NACK_NO_BOUNDS    11   /* ENABLE before SET_BOUNDS in this session */
#define HP_NACK_BOUNDS_SET   12   /* second SET_BOUNDS, or ZERO after SET_BOUNDS, in a session */
#define HP_NACK_NOT_HOMING   13   /* ZERO / CLEAR_FAULT outside the homing state */
#define HP_NACK_HOMING       14   /* ENABLE while in the homing state */
#define HP_NACK_SENSE        15   /* ENABLE: a current sense reads out of range at rest, or the
                                     motors were not off and the gimbals still for SENSE_CAL_MS */
#define HP_NACK_BACKOFF      16   /* SETPOINT while the firmware backs a gimbal off (overload) */

/* Result of feeding one byte */
#define HP_NONE   0   /* need more bytes */
#define HP_FRAME  1   /* a valid frame was decoded into *msg */
#define HP_REJECT 2   /* a frame was rejected; *reason says why */

/* Rejection reasons (also index of the counters) */
#define HP_R_BAD_COBS     1  /* a COBS code byte points past the end of the frame */
#define HP_R_TRUNCATED    2  /* too short: < 4 bytes, or body shorter than its type needs */
#define HP_R_BAD_CRC      3
#define HP_R_UNKNOWN_TYPE 4
#define HP_R_BAD_LENGTH   5  /* body longer than its type allows */
#define HP_R_OVERSIZE     6  /* more than HP_MAX_ENCODED bytes before the delimiter */

typedef struct {
    uint8_t type;
    uint32_t seq;
    uint32_t tag;                /* token (host -> device) or session number (device -> host) */
    uint8_t len;                 /* body length */
    uint8_t body[HP_MAX_BODY];
} hp_msg_t;

/* Session checks of a decoded host frame (after the parser's framing checks) */
#define HP_S_OK        0   /* token matches, seq greater than the last accepted one */
#define HP_S_BAD_TOKEN 1   /* no session, or the tag is not this session's token */
#define HP_S_STALE_SEQ 2   /* seq not greater than the last accepted one (duplicate / replay) */

typedef struct {
    uint32_t token;              /* 0 = no session */
    uint32_t last_seq;           /* seq of the last accepted frame (HELLO's seq at the start) */
} hp_session_t;

/* Start a session: token (non-zero) and the HELLO's seq as the last accepted seq. */
void hp_session_start(hp_session_t *s, uint32_t token, uint32_t hello_seq);
void hp_session_end(hp_session_t *s);
/* Check a non-HELLO frame; on HP_S_OK the frame's seq becomes the last accepted one. */
int hp_session_check(hp_session_t *s, const hp_msg_t *m);
/* Mix 32 bits into a hash state (token generation from timer / ADC noise). */
uint32_t hp_mix32(uint32_t h, uint32_t x);

typedef struct {
    uint16_t frames_ok;
    uint16_t bad_cobs;
    uint16_t truncated;
    uint16_t bad_crc;
    uint16_t unknown_type;
    uint16_t bad_length;
    uint16_t oversize;
} hp_counters_t;

typedef struct {
    uint8_t buf[HP_MAX_ENCODED];
    uint8_t len;
    uint8_t overflow;
    hp_counters_t cnt;
} hp_parser_t;

uint16_t hp_crc16(const uint8_t *data, uint16_t len);
uint16_t hp_crc16_update(uint16_t crc, uint8_t byte);

/* Expected body length of a host->device type, or -1 if the type is unknown. */
int hp_h2d_body_len(uint8_t type);

void hp_parser_init(hp_parser_t *p);
/* Feed one received byte. Returns HP_NONE, HP_FRAME (msg filled) or HP_REJECT (*reason set).
 * Empty frames (two delimiters in a row) are ignored silently. */
int hp_feed(hp_parser_t *p, uint8_t byte, hp_msg_t *msg, uint8_t *reason);
/* Decode one complete encoded frame (no delimiter); same checks as hp_feed. Returns HP_FRAME
 * or HP_REJECT. Does not touch counters. */
int hp_decode_frame(const uint8_t *enc, uint8_t enc_len, hp_msg_t *msg, uint8_t *reason);

/* Encode type/seq/tag/body into out (COBS + trailing 0x00). Returns bytes written, 0 if it does
 * not fit. out must have room for len + HP_MIN_PAYLOAD + 2 bytes. */
uint8_t hp_encode(uint8_t type, uint32_t seq, uint32_t tag, const uint8_t *body, uint8_t len,
                  uint8_t *out, uint8_t out_size);

/* The command limiter of the 1 kHz loop (see PROTOCOL.md, "Acceleration limit of the command"):
 * one tick of the commanded position/velocity (counts x 65536, per tick) following the reference
 * (counts x 256; this tick's and the previous tick's) with |v| <= VMAX, |dv| <= AMAX per tick,
 * |v| <= vcap unless braking by AMAX from above it (hp_catchup_cap: the stream's own speed),
 * never outside [lo, hi] (counts x 256). hil/sim_rig.py command_step is the same, bit for bit. */
void hp_command_step(int32_t *cmd_q16, int32_t *vel_q16, int32_t ref_q8, int32_t ref_prev_q8,
                     int32_t lo_q8, int32_t hi_q8, int32_t vcap_q16);
/* The command's speed cap for a SETPOINT's step (new target - previous target, counts x 256) over
 * dur ms (see PROTOCOL.md, "A late stream"): CATCHUP_GAIN_PCT % of the stream's own speed plus
 * CATCHUP_FLOOR_COUNTS_S, counts x 65536 per tick. A late or bunched stream is caught up at about
 * the plan's speed, not at VMAX. */
int32_t hp_catchup_cap(int32_t step_q8, uint16_t dur);
/* Distance moving at v this tick and then braking by AMAX per tick (0 for v <= 0). */
uint32_t hp_stop_dist(int32_t v);
int32_t hp_vmax_q16(void);
int32_t hp_amax_q16(void);

/* Motor-current sensing, one gimbal per tick (see PROTOCOL.md, "Current limit"): the ADC samples
 * of the last tick (raw_sum of n 10-bit readings of the filtered SENSE voltage), the duty applied
 * during them (duty_prev) and the PID's demand for this tick; returns HP_I_* bits and leaves the
 * duty cap of the current limiter in s->cap. hil/twin/firmware.py current_step is the same, bit for
 * bit (shared vectors). The bridge current is the motor current while the bridge conducts, so the
 * motor current is estimated as the filtered bridge current over the equally filtered |duty|.
 * The brake caps the drive too, before the limit, where the current rises fast towards it (a gimbal
 * driving into the foot: the drive's inertia would carry the foot on past the limit's moment). */
#define HP_I_OVER  1   /* the motor-current estimate is above the limit this tick */
#define HP_I_TRIP  2   /* the drive held back for OVERLOAD_MS (over, or halted capped or loaded): back off */
#define HP_I_SENSE 4   /* the sense reads at full scale, or nothing while the motor drives, or a
                          current while the motor is off: a broken or shorted sense wire */
typedef struct {             /* (16-bit fixed point: the AVR's tick budget) */
    int16_t i;           /* filtered bridge current above the offset, LSB x 16 (5/16 mA) */
    int16_t d_rc;        /* |duty| x 32 through the RC filter's lag ... */
    int16_t d;           /* ... and through the current's digital filter */
    uint16_t raw;        /* the last tick's mean reading, LSB x 16 */
    uint16_t cal;        /* the reading at rest (motors off, gimbals still), LSB x 16 */
    uint16_t off;        /* the offset taken at ENABLE, LSB x 16 */
    int16_t cap;         /* duty cap of the drive: the lower of the limiter's and the brake's */
    int16_t lim;         /* duty cap of the current limiter (DUTY_MAX when it is not holding back) */
    int16_t brk;         /* duty cap of the brake (DUTY_MAX when it is not braking) */
    int32_t es;          /* the margin i x I_SCALE - limit x d through the brake's slower filter */
    uint16_t still_ms;   /* ms since the gimbal's count last changed */
    uint16_t move_ms;    /* ms the gimbal has been moving (no BRAKE_STILL_MS without a count) */
    int32_t vs;          /* |commanded velocity| through the brake's slower filter */
    uint16_t calm_ms;    /* ms the command has not been accelerating */
    uint8_t free_n;      /* counts the gimbal made while more than BRAKE_LAG_COUNTS behind its command */
    uint16_t over_ms;    /* consecutive ms the limiter held the drive back */
    uint16_t low_ms, sat_ms, idle_ms, rest_ms;
} hp_current_t;

void hp_current_init(hp_current_t *s);
/* One tick. demand: the PID's demand of the previous tick (before the cap); still: the gimbal's
 * count did not change this tick; enabled: the motors may be driven (else only the filters and
 * the calibration run); vcmd: the command's velocity of the previous tick (counts x 65536 per
 * tick: an accelerating command draws a rising current, not braked). */
uint8_t hp_current_step(hp_current_t *s, uint16_t raw_sum, uint8_t n, int16_t duty_prev, int16_t demand,
                        uint8_t still, uint8_t enabled, uint16_t limit_ma, int32_t vcmd, uint16_t lag);
/* ENABLE's calibration: 0 if the reading at rest is in range and was taken long enough (the
 * offset is then the one used), else HP_NACK_SENSE. */
uint8_t hp_current_calibrate(hp_current_t *s);
/* The motor-current estimate, mA (telemetry). */
uint16_t hp_current_ma(const hp_current_t *s);

/* The servo of one gimbal (PID with velocity feed-forward, conditional-integration anti-windup),
 * in integer fixed point (the AVR's soft floats cost ~200 us an axis): the config.h gains as
 * coefficients (HP_K* in hilproto.c), the output in duty. hil/twin/firmware.py pid_step, bit for bit. */
typedef struct {
    int32_t vel16;       /* filtered measured velocity, counts/s x 16 */
    int32_t integ;       /* integral term, duty x 65536 */
} hp_pid_t;
/* Every tick, enabled or not: the measured count changed by dc since the last tick. */
void hp_pid_velocity(hp_pid_t *p, int32_t dc);
/* The demand (duty, |.| <= DUTY_MAX) for the error e_q16 = command - measured (counts x 65536) and
 * the command's velocity (counts x 65536 per tick); the integral winds only while the output is
 * not held at +-cap (the current limiter's cap, DUTY_MAX when it does not hold back) in e's way. */
int16_t hp_pid_step(hp_pid_t *p, int32_t e_q16, int32_t vcmd_q16, int16_t cap);

/* Little-endian helpers */
void hp_put_u16(uint8_t *p, uint16_t v);
void hp_put_u32(uint8_t *p, uint32_t v);
uint16_t hp_get_u16(const uint8_t *p);
uint32_t hp_get_u32(const uint8_t *p);

#ifdef __cplusplus
}
#endif
#endif
