/* test_parser.c -- native (gcc) harness for the firmware's protocol core hilproto.c.
 *
 * Reads commands on stdin, one per line, and answers on stdout (driven by
 * tests/test_hil_protocol.py against hil/test_vectors.json):
 *   D <hex>              feed the bytes to a fresh streaming parser; print one line per event,
 *                        "F <type> <seq> <tag> <bodyhex>" or "R <reason>", then
 *                        "C <frames_ok> <bad_cobs> <truncated> <bad_crc> <unknown_type> <bad_length> <oversize>"
 *   E <type> <seq> <tag> <hex>  encode a message, print "W <hex>"
 *   M <cmd> <vel> <ref> <ref_prev> <lo> <hi> [<vcap>]  one hp_command_step (vcap: VMAX if not
 *                        given); print "M <cmd> <vel>"
 *   A <step_q8> <dur>    print "A <hp_catchup_cap>"
 *   S <token> <last_seq> <hex>  session checks: a session with this token and last accepted seq
 *                        (token 0 = none); per decoded frame "V hello" (HELLO: not checked),
 *                        "V ok" / "V bad_token" / "V stale_seq"; a rejected frame "R <reason>"
 *                        (unknown_type with a valid CRC: "R unknown_type <verdict>")
 *   K <hex>              print "K <crc16 as 4 hex digits>"
 *   I <limit_ma> <tick> <tick> ...  one motor's current sensing from hp_current_init: each tick
 *                        "raw_sum,n,duty_prev,demand,still,enabled" runs hp_current_step and prints
 *                        "I <i> <d_rc> <d> <cal> <off> <raw> <cap> <over_ms> <low_ms>
 *                        <sat_ms> <idle_ms> <rest_ms> <events> <current_ma> <es> <still_ms> <move_ms> <lim> <brk> <vs> <calm_ms>" (a tick may add
 *                        ",vcmd" and ",vcmd,lag", the command's velocity and the gimbal's distance from
 *                        its command in counts; 0 if not); "cal" runs
 *                        hp_current_calibrate and prints "C <nack code, 0 = ok>"
 *   P <tick> <tick> ...  one gimbal's servo from rest: each tick "dc,e_q16,vcmd_q16,cap" runs
 *                        hp_pid_velocity(dc) then hp_pid_step and prints "P <demand> <vel16> <integ>"
 *   Z <seed> <n> <len>   n random streams of up to len bytes (plus truncated/bit-flipped valid
 *                        frames); checks invariants; prints "Z ok <frames> <rejects>" or "Z FAIL ..."
 */
#define _POSIX_C_SOURCE 200809L   /* strtok_r */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "hilproto.h"

static const char *reason_name(uint8_t r)
{
    switch (r) {
    case HP_R_BAD_COBS: return "bad_cobs";
    case HP_R_TRUNCATED: return "truncated";
    case HP_R_BAD_CRC: return "bad_crc";
    case HP_R_UNKNOWN_TYPE: return "unknown_type";
    case HP_R_BAD_LENGTH: return "bad_length";
    case HP_R_OVERSIZE: return "oversize";
    default: return "?";
    }
}

static int unhex(const char *s, uint8_t *out, int max)
{
    int n = 0;
    while (s[0] && s[1] && n < max) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1) break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static void puthex(const uint8_t *b, int n)
{
    int i;
    for (i = 0; i < n; i++) printf("%02x", b[i]);
}

static uint32_t rng = 1;
static uint32_t rnd(void) { rng = rng * 1664525u + 1013904223u; return rng >> 8; }

static int fuzz(uint32_t seed, int n, int maxlen)
{
    hp_parser_t p;
    hp_msg_t m;
    uint8_t reason, buf[512];
    long frames = 0, rejects = 0;
    int it, i;
    rng = seed ? seed : 1;
    hp_parser_init(&p);
    for (it = 0; it < n; it++) {
        int len = (int)(rnd() % (unsigned)maxlen) + 1, kind = (int)(rnd() % 4);
        if (kind == 0) {                       /* random bytes, zero-rich */
            for (i = 0; i < len; i++) buf[i] = (rnd() % 4 == 0) ? 0 : (uint8_t)rnd();
        } else {                               /* a valid frame, then truncated or bit-flipped */
            uint8_t body[24];
            uint8_t t = (uint8_t)(1 + rnd() % 13);
            int bl = hp_h2d_body_len(t);
            for (i = 0; i < 24; i++) body[i] = (uint8_t)rnd();
            len = hp_encode(t, rnd(), rnd(), body, (uint8_t)bl, buf, 96);
            if (len < 2) { printf("Z FAIL encode\n"); return 1; }
            if (hp_feed(&p, 0, &m, &reason) == HP_REJECT) rejects++;   /* resync after junk */
            if (kind == 3) {                                        /* intact: must decode */
                int got = 0;
                for (i = 0; i < len; i++) {
                    int r = hp_feed(&p, buf[i], &m, &reason);
                    if (r == HP_REJECT) { printf("Z FAIL valid frame rejected (%s)\n", reason_name(reason)); return 1; }
                    if (r == HP_FRAME) {
                        got = 1; frames++;
                        if (m.type != t || m.len != bl || memcmp(m.body, body, (size_t)bl)) { printf("Z FAIL wrong decode\n"); return 1; }
                    }
                }
                if (!got) { printf("Z FAIL valid frame lost\n"); return 1; }
                continue;
            }
            if (kind == 1) {
                /* drop 1..len-1 bytes before the delimiter: must be rejected */
                int keep = (int)(rnd() % (unsigned)(len - 1));      /* encoded bytes kept */
                buf[keep] = 0;
                len = keep + 1;
                for (i = 0; i < len; i++) {
                    int r = hp_feed(&p, buf[i], &m, &reason);
                    if (r == HP_FRAME) { printf("Z FAIL truncated frame accepted\n"); return 1; }
                    if (r == HP_REJECT) rejects++;
                }
                continue;
            } else {
                int bit = (int)(rnd() % (unsigned)((len - 1) * 8));
                buf[bit / 8] ^= (uint8_t)(1u << (bit % 8));
                if (buf[bit / 8] == 0) buf[bit / 8] = 0x55;          /* keep the delimiter unique */
            }
        }
        for (i = 0; i < len; i++) {
            int r = hp_feed(&p, buf[i], &m, &reason);
            if (r == HP_FRAME) {
                int want = hp_h2d_body_len(m.type);
                if (want < 0 || want != m.len) { printf("Z FAIL bad frame type %u len %u\n", m.type, m.len); return 1; }
                frames++;
            } else if (r == HP_REJECT) {
                rejects++;
            }
        }
    }
    {
        hp_counters_t *c = &p.cnt;
        long sum = (long)c->bad_cobs + c->truncated + c->bad_crc + c->unknown_type + c->bad_length + c->oversize;
        if ((long)(uint16_t)frames != c->frames_ok || (long)(uint16_t)rejects != (uint16_t)sum) {
            printf("Z FAIL counters frames %ld/%u rejects %ld/%ld\n", frames, c->frames_ok, rejects, sum);
            return 1;
        }
    }
    printf("Z ok %ld %ld\n", frames, rejects);
    return 0;
}

int main(void)
{
    static char line[65536];
    static uint8_t bytes[4096];
    int fails = 0;
    while (fgets(line, sizeof(line), stdin)) {
        char *arg = line + 2;
        line[strcspn(line, "\r\n")] = 0;
        if (line[0] == 'D') {
            hp_parser_t p;
            hp_msg_t m;
            uint8_t reason;
            int n = unhex(arg, bytes, sizeof(bytes)), i;
            hp_parser_init(&p);
            for (i = 0; i < n; i++) {
                int r = hp_feed(&p, bytes[i], &m, &reason);
                if (r == HP_FRAME) {
                    printf("F %u %lu %lu ", m.type, (unsigned long)m.seq, (unsigned long)m.tag);
                    puthex(m.body, m.len);
                    printf("\n");
                } else if (r == HP_REJECT) {
                    printf("R %s\n", reason_name(reason));
                }
            }
            printf("C %u %u %u %u %u %u %u\n", p.cnt.frames_ok, p.cnt.bad_cobs, p.cnt.truncated,
                   p.cnt.bad_crc, p.cnt.unknown_type, p.cnt.bad_length, p.cnt.oversize);
        } else if (line[0] == 'M') {
            long c, v, r, rp, lo, hi, cap = hp_vmax_q16();
            int32_t c32, v32;
            int got = sscanf(arg, "%ld %ld %ld %ld %ld %ld %ld", &c, &v, &r, &rp, &lo, &hi, &cap);
            if (got != 6 && got != 7) { printf("M ERR\n"); continue; }
            c32 = (int32_t)c; v32 = (int32_t)v;
            hp_command_step(&c32, &v32, (int32_t)r, (int32_t)rp, (int32_t)lo, (int32_t)hi, (int32_t)cap);
            printf("M %ld %ld\n", (long)c32, (long)v32);
        } else if (line[0] == 'A') {
            long st; unsigned dur;
            if (sscanf(arg, "%ld %u", &st, &dur) == 2 && dur > 0) printf("A %ld\n", (long)hp_catchup_cap((int32_t)st, (uint16_t)dur));
            else printf("A ERR\n");
        } else if (line[0] == 'S') {
            hp_parser_t p;
            hp_session_t ss;
            hp_msg_t m;
            uint8_t reason;
            unsigned long tok, last;
            char hex[8192] = "";
            int n, i;
            static const char *vname[] = {"ok", "bad_token", "stale_seq"};
            if (sscanf(arg, "%lu %lu %8191s", &tok, &last, hex) < 3) { printf("V ERR\n"); continue; }
            n = unhex(hex, bytes, sizeof(bytes));
            hp_parser_init(&p);
            hp_session_end(&ss);
            if (tok) hp_session_start(&ss, (uint32_t)tok, (uint32_t)last);
            for (i = 0; i < n; i++) {
                int r = hp_feed(&p, bytes[i], &m, &reason);
                if (r == HP_FRAME) {
                    if (m.type == HP_HELLO) printf("V hello\n");
                    else printf("V %s\n", vname[hp_session_check(&ss, &m)]);
                } else if (r == HP_REJECT) {
                    if (reason == HP_R_UNKNOWN_TYPE) printf("R unknown_type %s\n", vname[hp_session_check(&ss, &m)]);
                    else printf("R %s\n", reason_name(reason));
                }
            }
            printf("L %lu\n", (unsigned long)ss.last_seq);
        } else if (line[0] == 'E') {
            unsigned t;
            unsigned long s, tag;
            char hex[1024] = "";
            uint8_t body[HP_MAX_BODY + 8], out[HP_MAX_ENCODED + 8];
            int bl, n;
            if (sscanf(arg, "%u %lu %lu %1023s", &t, &s, &tag, hex) < 3) { printf("W ERR\n"); continue; }
            bl = unhex(hex, body, sizeof(body));
            n = hp_encode((uint8_t)t, (uint32_t)s, (uint32_t)tag, body, (uint8_t)bl, out, sizeof(out));
            printf("W ");
            puthex(out, n);
            printf("\n");
        } else if (line[0] == 'I') {
            hp_current_t cs;
            unsigned lim;
            char *tok, *save = NULL;
            if (sscanf(arg, "%u", &lim) != 1) { printf("I ERR\n"); continue; }
            hp_current_init(&cs);
            tok = strtok_r(arg, " ", &save);            /* the limit */
            while ((tok = strtok_r(NULL, " ", &save)) != NULL) {
                unsigned rs, n, still, en;
                int dp, dm;
                long vc = 0;
                unsigned lag = 0;
                if (!strcmp(tok, "cal")) { printf("C %u\n", hp_current_calibrate(&cs)); continue; }
                if (sscanf(tok, "%u,%u,%d,%d,%u,%u,%ld,%u", &rs, &n, &dp, &dm, &still, &en, &vc, &lag) < 6) { printf("I ERR %s\n", tok); break; }
                {
                    uint8_t ev = hp_current_step(&cs, (uint16_t)rs, (uint8_t)n, (int16_t)dp, (int16_t)dm,
                                                 (uint8_t)still, (uint8_t)en, (uint16_t)lim, (int32_t)vc, (uint16_t)lag);
                    printf("I %d %d %d %u %u %u %d %u %u %u %u %u %u %u %ld %u %u %d %d %ld %u\n", cs.i, cs.d_rc, cs.d,
                           cs.cal, cs.off, cs.raw, cs.cap, cs.over_ms, cs.low_ms, cs.sat_ms, cs.idle_ms, cs.rest_ms, ev,
                           hp_current_ma(&cs), (long)cs.es, cs.still_ms, cs.move_ms, cs.lim, cs.brk, (long)cs.vs,
                           cs.calm_ms);
                }
            }
        } else if (line[0] == 'P') {
            hp_pid_t ps = {0, 0};
            char *tok, *save = NULL;
            for (tok = strtok_r(arg, " ", &save); tok != NULL; tok = strtok_r(NULL, " ", &save)) {
                long dc, e, v;
                int cap;
                if (sscanf(tok, "%ld,%ld,%ld,%d", &dc, &e, &v, &cap) != 4) { printf("P ERR %s\n", tok); break; }
                hp_pid_velocity(&ps, (int32_t)dc);
                {
                    int16_t dm = hp_pid_step(&ps, (int32_t)e, (int32_t)v, (int16_t)cap);
                    printf("P %d %ld %ld\n", dm, (long)ps.vel16, (long)ps.integ);
                }
            }
        } else if (line[0] == 'K') {
            int n = unhex(arg, bytes, sizeof(bytes));
            printf("K %04x\n", hp_crc16(bytes, (uint16_t)n));
        } else if (line[0] == 'Z') {
            unsigned seed; int n, len;
            if (sscanf(arg, "%u %d %d", &seed, &n, &len) == 3) fails |= fuzz(seed, n, len);
        }
        fflush(stdout);
    }
    return fails;
}
