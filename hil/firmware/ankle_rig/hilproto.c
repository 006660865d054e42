/* hilproto.c -- COBS framing, CRC-16/XMODEM and the receive parser, the command limiter and the
 * current sensing of the 1 kHz loop (see hilproto.h). */
#include "hilproto.h"
#include "config.h"      /* limits, rates and the current-sense constants */

/* CRC-16/XMODEM a nibble at a time (16-entry table, 32 bytes): ~6x faster than bit by bit on
 * the AVR, which matters at 1 kHz (a telemetry frame is ~50 bytes) */
static const uint16_t crc_nib[16] = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7,
    0x8108, 0x9129, 0xA14A, 0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF,
};

uint16_t hp_crc16_update(uint16_t crc, uint8_t byte)
{
    crc = (uint16_t)(crc << 4) ^ crc_nib[(crc >> 12) ^ (byte >> 4)];
    crc = (uint16_t)(crc << 4) ^ crc_nib[(crc >> 12) ^ (byte & 0x0F)];
    return crc;
}

uint16_t hp_crc16(const uint8_t *data, uint16_t len)
{
    uint16_t crc = 0;
    while (len--)
        crc = hp_crc16_update(crc, *data++);
    return crc;
}

int hp_h2d_body_len(uint8_t type)
{
    switch (type) {
    case HP_HELLO: return 1;
    case HP_ENABLE: case HP_DISABLE: case HP_ZERO: case HP_ESTOP: case HP_CLEAR_FAULT:
    case HP_HEARTBEAT: case HP_GET_STATUS: case HP_HOME_BEGIN: case HP_HOME_END: return 0;
    case HP_SETPOINT: return 10;
    case HP_SET_BOUNDS: return 20;
    case HP_SET_TELEMETRY_RATE: return 2;
    default: return -1;
    }
}

void hp_parser_init(hp_parser_t *p)
{
    uint8_t *b = (uint8_t *)p;
    uint16_t i;
    for (i = 0; i < sizeof(*p); i++)
        b[i] = 0;
}

int hp_decode_frame(const uint8_t *enc, uint8_t enc_len, hp_msg_t *msg, uint8_t *reason)
{
    uint8_t dec[HP_MAX_ENCODED];
    uint8_t n = 0, i = 0;
    int want;
    uint16_t crc;

    if (enc_len > HP_MAX_ENCODED) { *reason = HP_R_OVERSIZE; return HP_REJECT; }
    /* COBS decode */
    while (i < enc_len) {
        uint8_t code = enc[i++];
        uint8_t k;
        if (code == 0 || (uint16_t)i + code - 1 > enc_len) { *reason = HP_R_BAD_COBS; return HP_REJECT; }
        for (k = 1; k < code; k++)
            dec[n++] = enc[i++];
        if (code != 0xFF && i < enc_len)
            dec[n++] = 0;
    }
    if (n < HP_MIN_PAYLOAD) { *reason = HP_R_TRUNCATED; return HP_REJECT; }
    crc = hp_crc16(dec, (uint16_t)(n - 2));
    if (((uint16_t)dec[n - 2] << 8 | dec[n - 1]) != crc) { *reason = HP_R_BAD_CRC; return HP_REJECT; }
    msg->type = dec[0];
    msg->seq = hp_get_u32(dec + 1);
    msg->tag = hp_get_u32(dec + 5);
    msg->len = 0;
    want = hp_h2d_body_len(dec[0]);
    if (want < 0) { *reason = HP_R_UNKNOWN_TYPE; return HP_REJECT; }
    if (n - HP_MIN_PAYLOAD < want) { *reason = HP_R_TRUNCATED; return HP_REJECT; }
    if (n - HP_MIN_PAYLOAD > want) { *reason = HP_R_BAD_LENGTH; return HP_REJECT; }
    msg->len = (uint8_t)(n - HP_MIN_PAYLOAD);
    for (i = 0; i < msg->len; i++)
        msg->body[i] = dec[HP_HDR_LEN + i];
    return HP_FRAME;
}

int hp_feed(hp_parser_t *p, uint8_t byte, hp_msg_t *msg, uint8_t *reason)
{
    int r;
    if (byte != 0) {
        if (p->len < HP_MAX_ENCODED)
            p->buf[p->len++] = byte;
        else
            p->overflow = 1;
        return HP_NONE;
    }
    /* delimiter: a frame is complete */
    if (p->overflow) {
        p->overflow = 0; p->len = 0;
        p->cnt.oversize++;
        *reason = HP_R_OVERSIZE;
        return HP_REJECT;
    }
    if (p->len == 0)
        return HP_NONE;                     /* empty frame: idle / resync, ignored */
    r = hp_decode_frame(p->buf, p->len, msg, reason);
    p->len = 0;
    if (r == HP_FRAME) {
        p->cnt.frames_ok++;
        return HP_FRAME;
    }
    switch (*reason) {
    case HP_R_BAD_COBS: p->cnt.bad_cobs++; break;
    case HP_R_TRUNCATED: p->cnt.truncated++; break;
    case HP_R_BAD_CRC: p->cnt.bad_crc++; break;
    case HP_R_UNKNOWN_TYPE: p->cnt.unknown_type++; break;
    case HP_R_BAD_LENGTH: p->cnt.bad_length++; break;
    default: p->cnt.oversize++; break;
    }
    return HP_REJECT;
}

uint8_t hp_encode(uint8_t type, uint32_t seq, uint32_t tag, const uint8_t *body, uint8_t len,
                  uint8_t *out, uint8_t out_size)
{
    uint8_t raw[HP_MAX_PAYLOAD];
    uint8_t n = 0, i, code_pos, code, o;
    uint16_t crc;
    if ((uint16_t)len + HP_MIN_PAYLOAD > HP_MAX_PAYLOAD)
        return 0;
    raw[n++] = type;
    hp_put_u32(raw + n, seq); n += 4;
    hp_put_u32(raw + n, tag); n += 4;
    for (i = 0; i < len; i++)
        raw[n++] = body[i];
    crc = hp_crc16(raw, n);
    raw[n++] = (uint8_t)(crc >> 8);
    raw[n++] = (uint8_t)crc;
    /* COBS encode (n < 254, so one code byte per zero plus one) */
    if ((uint16_t)n + 2 > out_size)
        return 0;
    o = 1; code_pos = 0; code = 1;
    for (i = 0; i < n; i++) {
        if (raw[i] == 0) {
            out[code_pos] = code;
            code_pos = o++;
            code = 1;
        } else {
            out[o++] = raw[i];
            code++;
        }
    }
    out[code_pos] = code;
    out[o++] = 0;
    return o;
}

void hp_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
void hp_put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);
}
uint16_t hp_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (uint16_t)p[1] << 8); }
uint32_t hp_get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

void hp_session_start(hp_session_t *s, uint32_t token, uint32_t hello_seq)
{
    s->token = token;
    s->last_seq = hello_seq;
}

void hp_session_end(hp_session_t *s)
{
    s->token = 0;
    s->last_seq = 0;
}

int hp_session_check(hp_session_t *s, const hp_msg_t *m)
{
    if (s->token == 0 || m->tag != s->token)
        return HP_S_BAD_TOKEN;
    /* strictly increasing, no wrap: once last_seq = 0xFFFFFFFF nothing is accepted until the next
     * HELLO (at 1000 frames/s that is 49 days into a session) */
    if (m->seq <= s->last_seq)
        return HP_S_STALE_SEQ;
    s->last_seq = m->seq;
    return HP_S_OK;
}

uint32_t hp_mix32(uint32_t h, uint32_t x)
{
    /* murmur3-style finaliser over h ^ x: every input bit affects every output bit */
    h ^= x;
    h ^= h >> 16; h *= 0x85EBCA6BUL;
    h ^= h >> 13; h *= 0xC2B2AE35UL;
    h ^= h >> 16;
    return h;
}

/* ---------------- the command limiter (controlTick; hil/sim_rig.py command_step) ----------------
 * Limits per control tick in counts x 65536, truncated: the effective limits are at most the
 * compiled ones (VMAX 11796 = 179.99 counts/s, AMAX 47 = 717.2 counts/s^2 at 180 / 720). */
#define VMAX_Q16 ((int32_t)(((int64_t)VMAX_COUNTS_S << 16) / CONTROL_RATE_HZ))
#define AMAX_Q16 ((int32_t)(((int64_t)AMAX_COUNTS_S2 << 16) / ((int64_t)CONTROL_RATE_HZ * CONTROL_RATE_HZ)))
#define AMAX_RECIP ((uint32_t)(65536UL / AMAX_Q16 + 1))   /* v * this >> 16 ~ v / A (v < 2^16) */

int32_t hp_vmax_q16(void) { return VMAX_Q16; }
int32_t hp_amax_q16(void) { return AMAX_Q16; }

uint32_t hp_stop_dist(int32_t v)
{
    uint16_t u, q;
    if (v <= 0) return 0;
    if (v > 65535L) return 0xFFFFFFFFUL;  /* (a reference racing ahead -- |vref| can exceed VMAX
                                             when a short ramp follows a long one): never fits */
    u = (uint16_t)v;
    q = (uint16_t)(((uint32_t)u * AMAX_RECIP) >> 16); /* u / A or one more: no division on the AVR */
    if ((uint32_t)q * AMAX_Q16 > u) q--;
    return (uint32_t)(q + 1) * u - (uint32_t)AMAX_Q16 * (((uint32_t)q * (q + 1)) >> 1);
}

int32_t hp_catchup_cap(int32_t step_q8, uint16_t dur)
{
    /* |step| <= VMAX x dur + 1/256 (the SETPOINT check), so |step| x 256 / dur < 2^16 */
    uint32_t as = (uint32_t)(step_q8 < 0 ? -step_q8 : step_q8);
    return (int32_t)((as * 256UL / dur) * CATCHUP_GAIN_PCT / 100UL + CATCHUP_FLOOR_COUNTS_S * 65536UL / CONTROL_RATE_HZ);
}

void hp_command_step(int32_t *cmd_q16, int32_t *vel_q16, int32_t ref_q8, int32_t ref_prev_q8,
                     int32_t lo_q8, int32_t hi_q8, int32_t vcap_q16)
{
    const int32_t A = AMAX_Q16;
    const int32_t vref = (ref_q8 - ref_prev_q8) * 256L;
    const int32_t err = ref_q8 * 256L - *cmd_q16;
    const int8_t sg = err < 0 ? -1 : 1;
    const int32_t ae = err < 0 ? -err : err;
    const int32_t v0 = *vel_q16;
    const int32_t w = sg > 0 ? v0 - vref : vref - v0;   /* towards the reference, relative to it */
    const int32_t lo = lo_q8 * 256L, hi = hi_q8 * 256L;
    int32_t wn = w - A, vd;
    /* 1. catch-up: of w + A, w and the landing velocity ae (if within w +- A), the largest whose
     *    stop distance fits in the distance to the reference; else brake (w - A) */
    if (w + A <= ae && hp_stop_dist(w + A) <= (uint32_t)ae) {
        wn = w + A;
    } else {
        if (w <= ae && hp_stop_dist(w) <= (uint32_t)ae) wn = w;
        if (ae >= w - A && ae <= w + A && ae > wn && hp_stop_dist(ae) <= (uint32_t)ae) wn = ae;
    }
    vd = vref + (sg > 0 ? wn : -wn);                   /* within v0 +- A */
    /* 2. |v| <= VMAX (moves vd towards v0: still within v0 +- A) */
    if (vd > VMAX_Q16) vd = VMAX_Q16;
    if (vd < -VMAX_Q16) vd = -VMAX_Q16;
    /* 2b. |v| <= the stream's cap, unless braking by A from above it (within v0 +- A likewise) */
    {
        const int32_t av0 = v0 < 0 ? -v0 : v0;
        const int32_t cap = av0 - A > vcap_q16 ? av0 - A : vcap_q16;
        if (vd > cap) vd = cap;
        if (vd < -cap) vd = -cap;
    }
    /* 3. towards a bound: if the stop distance does not fit before it, the previous velocity if
     *    that fits, else brake (which fits, by induction from rest at ENABLE) */
    if (vd > 0 && hp_stop_dist(vd) > (uint32_t)(hi - *cmd_q16))
        vd = (v0 < vd && (v0 <= 0 || hp_stop_dist(v0) <= (uint32_t)(hi - *cmd_q16))) ? v0 : v0 - A;
    else if (vd < 0 && hp_stop_dist(-vd) > (uint32_t)(*cmd_q16 - lo))
        vd = (v0 > vd && (v0 >= 0 || hp_stop_dist(-v0) <= (uint32_t)(*cmd_q16 - lo))) ? v0 : v0 + A;
    *vel_q16 = vd;
    *cmd_q16 += vd;
    if (*cmd_q16 > hi) { *cmd_q16 = hi; *vel_q16 = 0; }   /* belt and braces: never taken */
    if (*cmd_q16 < lo) { *cmd_q16 = lo; *vel_q16 = 0; }
}

/* ---------------- motor-current sensing (controlTick; hil/twin/firmware.py current_step) ----------------
 * All integer, counts of ms: the same in the firmware and in its Python mirror, bit for bit. */
static const uint16_t RECIP[9] = {0, 0, 32768U, 21845U, 16384U, 13107U, 10923U, 9362U, 8192U};   /* 65536 / n */
/* motor current (mA) = i x I_SCALE / max(d, D_MIN): i/16 LSB x SENSE_MA_PER_LSB over the duty d/32/255 */
#define I_SCALE ((int32_t)SENSE_MA_PER_LSB * 255 * 32 / 16)
#define D_MIN ((int16_t)(CURRENT_DUTY_MIN * 32))
#define I_IDLE_MAX ((int16_t)(SENSE_IDLE_MAX_MA * 16 / SENSE_MA_PER_LSB))

void hp_current_init(hp_current_t *s)
{
    uint8_t *b = (uint8_t *)s;
    uint16_t i;
    for (i = 0; i < sizeof(*s); i++)
        b[i] = 0;
    s->cap = s->lim = s->brk = DUTY_MAX;
}

uint8_t hp_current_step(hp_current_t *s, uint16_t raw_sum, uint8_t n, int16_t duty_prev, int16_t demand,
                        uint8_t still, uint8_t enabled, uint16_t limit_ma, int32_t vcmd, uint16_t lag)
{
    uint8_t ev = 0, over, brake;
    int16_t x, d, lim = s->lim, brk = s->brk, i = s->i, d_rc = s->d_rc, df = s->d;
    int16_t ad = duty_prev < 0 ? -duty_prev : duty_prev;
    int16_t am = demand < 0 ? -demand : demand;
    uint16_t raw = s->raw, rest = s->rest_ms;
    int32_t i_scaled, ld, e;
    if (n > 8) n = 8;
    if (n) {                               /* the mean of the tick's samples, LSB x 16 */
        raw = n == 1 ? raw_sum << 4 : (uint16_t)(((uint32_t)raw_sum * RECIP[n]) >> 12);
        if (raw_sum >= (uint16_t)n * SENSE_SAT_LSB) {          /* at full scale: a short, wrong wiring */
            if (s->sat_ms < 60000) s->sat_ms++;
        } else {
            s->sat_ms = 0;
        }
        s->raw = raw;
    }
    if (s->sat_ms >= SENSE_SAT_MS) ev |= HP_I_SENSE;
    /* the reading at rest (motors off, gimbal still, the RC filter settled): ENABLE's offset */
    if (duty_prev == 0 && still) {
        if (rest < 60000) rest++;
    } else {
        rest = 0;
    }
    s->rest_ms = rest;
    /* moving: a count at most BRAKE_STILL_MS apart, for move_ms */
    if (!still) s->still_ms = 0;
    else if (s->still_ms < 60000) s->still_ms++;
    if (s->still_ms > BRAKE_STILL_MS) s->move_ms = 0;
    else if (s->move_ms < 60000) s->move_ms++;
    /* the command accelerating (|v| ahead of its own slower filter): its current rises too */
    if (vcmd < 0) vcmd = -vcmd;
    s->vs += (vcmd - s->vs) >> BRAKE_SLOW_SHIFT;
    if (vcmd - s->vs > BRAKE_ACCEL_Q16) s->calm_ms = 0;
    else if (s->calm_ms < 60000) s->calm_ms++;
    /* behind its command and counting on: catching up, not held */
    if (lag <= BRAKE_LAG_COUNTS) s->free_n = 0;
    else if (!still && s->free_n < 255) s->free_n++;
    if (rest == SENSE_SETTLE_MS) s->cal = raw;
    else if (rest > SENSE_SETTLE_MS) s->cal += ((int16_t)(raw - s->cal)) >> 3;
    /* filtered bridge current and |duty|, the same digital filter after the RC's lag */
    x = raw > s->off ? (int16_t)(raw - s->off) : 0;
    i += (int16_t)(x - i) >> CURRENT_FILTER_SHIFT;
    d_rc += (int16_t)(((int16_t)(ad << 5) - d_rc) * 3) >> 3;
    df += (int16_t)(d_rc - df) >> CURRENT_FILTER_SHIFT;
    s->i = i;
    s->d_rc = d_rc;
    s->d = df;
    if (!enabled) {
        s->cap = s->lim = s->brk = DUTY_MAX;
        s->es = 0;
        s->free_n = 0;
        s->over_ms = s->low_ms = s->idle_ms = 0;
        return ev;
    }
    d = df > D_MIN ? df : D_MIN;
    i_scaled = (int32_t)i * I_SCALE;
    ld = (int32_t)limit_ma * d;
    /* the limiter: motor current = bridge current / duty above the limit -> cap the drive; the
     * brake: a moving gimbal whose smoothed margin es says above BRAKE_FROM_16THS/16 of it (the servo's
     * count steps swing the current +-0.3 A), the margin e predicted BRAKE_LEAD x (e - es) ahead, the
     * gimbal within BRAKE_LAG_COUNTS of its command (lag: |command - count| of the last tick) or, further
     * behind, not BRAKE_FREE_COUNTS counts on since (a foot holds it) */
    e = i_scaled - ld;
    s->es += (e - s->es) >> BRAKE_SLOW_SHIFT;
    over = e > 0;
    brake = !over && s->move_ms >= BRAKE_MOVING_MS && s->calm_ms >= BRAKE_MOVING_MS
            && (lag <= BRAKE_LAG_COUNTS || s->free_n < BRAKE_FREE_COUNTS)
            && s->es * 16 > -ld * (16 - BRAKE_FROM_16THS)
            && e + BRAKE_LEAD * (e - s->es) > 0;
    if (over) {
        if (lim > ad) lim = ad;
        lim -= CAP_DOWN;
        if (lim < 0) lim = 0;
        ev |= HP_I_OVER;
    } else if (lim < DUTY_MAX) {
        lim += CAP_UP;
        if (lim > DUTY_MAX) lim = DUTY_MAX;
    }
    if (brake) {                           /* the brake's own cap: back within ~60 ms of a false alarm */
        if (brk > ad) brk = ad;
        brk -= BRAKE_DOWN;
        if (brk < 0) brk = 0;
    } else if (brk < DUTY_MAX) {
        brk += BRAKE_UP;
        if (brk > DUTY_MAX) brk = DUTY_MAX;
    }
    s->lim = lim;
    s->brk = brk;
    s->cap = lim < brk ? lim : brk;
    /* held back: over the limit, or halted HALT_MS with the servo demanding more than the cap (a
     * moving gimbal was only slowed: a false alarm of the brake in free motion does not trip), or
     * still HELD_STILL_MS drawing above HELD_FROM_8THS/8 of the limit and HELD_MIN_MA (a foot holds
     * it, whatever the cap: a free gimbal drawing that much makes a count sooner) */
    if (over || (s->still_ms >= HALT_MS && s->cap < DUTY_MAX && am > s->cap)
        || (s->still_ms >= HELD_STILL_MS && i_scaled * 8 > ld * HELD_FROM_8THS
            && i_scaled > (int32_t)HELD_MIN_MA * d)) {
        if (s->over_ms < 60000) s->over_ms++;
        if (s->over_ms >= OVERLOAD_MS) ev |= HP_I_TRIP;
    } else {
        s->over_ms = 0;
    }
    /* driven, a motor draws at least its friction current: the ms driven reading less, less those
     * reading more (a broken wire reads nothing whenever it is driven, however briefly) */
    if (ad >= SENSE_CHECK_DUTY) {
        if (i_scaled < (int32_t)SENSE_MIN_MA * d) {
            if (s->low_ms < 60000) s->low_ms++;
        } else if (s->low_ms) {
            s->low_ms--;
        }
    }
    if (s->low_ms >= SENSE_LOW_MS) ev |= HP_I_SENSE;
    /* off, a motor draws nothing: reading a current, a stuck driver or a sense wire held up */
    if (duty_prev == 0) {
        if (s->idle_ms < 60000) s->idle_ms++;
    } else {
        s->idle_ms = 0;
    }
    if (s->idle_ms >= SENSE_CAL_MS && i > I_IDLE_MAX) ev |= HP_I_SENSE;
    return ev;
}

uint8_t hp_current_calibrate(hp_current_t *s)
{
    if (s->rest_ms < SENSE_CAL_MS || s->cal > SENSE_OFFSET_MAX_LSB * 16)
        return HP_NACK_SENSE;
    s->off = s->cal;
    s->i = s->d_rc = s->d = 0;
    s->es = 0;
    s->cap = s->lim = s->brk = DUTY_MAX;
    s->over_ms = s->low_ms = s->idle_ms = 0;
    return 0;
}

uint16_t hp_current_ma(const hp_current_t *s)
{
    int32_t ma = (int32_t)s->i * I_SCALE / (s->d > D_MIN ? s->d : D_MIN);
    return (uint16_t)(ma > 65535L ? 65535L : ma);
}

/* ---------------- the servo (controlTick; hil/twin/firmware.py pid_step) ----------------
 * u (duty x 256) = KP e + I - KD v + KFF vcmd, from config.h's gains: e (counts x 65536, clamped
 * to +-64 counts: the output saturates long before), v filtered counts/s x 16. */
#define HP_KP_Q4   ((int32_t)(PID_KP * 16.0f + 0.5f))                                  /* >> 12 */
#define HP_KI_Q8   ((int32_t)(PID_KI / CONTROL_RATE_HZ * 256.0f + 0.5f))               /* >> 8, integ x 65536 */
#define HP_KD_Q10  ((int32_t)(PID_KD * 16.0f * 1024.0f + 0.5f))                        /* >> 10 */
#define HP_KFF_Q7  ((int32_t)(PID_KFF * CONTROL_RATE_HZ * 256.0f / 65536.0f * 128.0f + 0.5f))   /* >> 7 */
#define HP_VF_Q10  ((int32_t)(VEL_FILTER * 1024.0f + 0.5f))
#define HP_I_MAX   ((int32_t)(PID_I_LIMIT * 65536.0f))
#define HP_E_MAX   (64L * 65536L)

void hp_pid_velocity(hp_pid_t *p, int32_t dc)
{
    if (dc > 8) dc = 8;
    if (dc < -8) dc = -8;
    p->vel16 += ((dc * (16L * CONTROL_RATE_HZ) - p->vel16) * HP_VF_Q10) >> 10;
}

int16_t hp_pid_step(hp_pid_t *p, int32_t e_q16, int32_t vcmd_q16, int16_t cap)
{
    int32_t e = e_q16 > HP_E_MAX ? HP_E_MAX : e_q16 < -HP_E_MAX ? -HP_E_MAX : e_q16;
    int32_t u_pd = ((e * HP_KP_Q4) >> 12) - ((p->vel16 * HP_KD_Q10) >> 10) + ((vcmd_q16 * HP_KFF_Q7) >> 7);
    int32_t u = u_pd + (p->integ >> 8), lim = (int32_t)cap << 8;
    if (!((u > lim && e > 0) || (u < -lim && e < 0))) {
        p->integ += (e * HP_KI_Q8) >> 8;
        if (p->integ > HP_I_MAX) p->integ = HP_I_MAX;
        if (p->integ < -HP_I_MAX) p->integ = -HP_I_MAX;
    }
    u = u_pd + (p->integ >> 8);
    if (u > DUTY_MAX * 256L) u = DUTY_MAX * 256L;
    if (u < -DUTY_MAX * 256L) u = -DUTY_MAX * 256L;
    return (int16_t)(u >= 0 ? (u + 128) >> 8 : -((-u + 128) >> 8));
}
