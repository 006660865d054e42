/* ankle_emu.c -- the rig firmware on an emulated ATmega2560 (simavr) with a simulated plant.
 *
 *   ankle_emu FIRMWARE.elf [--sim-axes TZ,TY,PZ,PY] [--backlash-deg B] [--speed X]
 *             [--start-deg PSI,THETA] [--foot-rom DF,PF,INV,EV [--side right|left]]
 *   ankle_emu --selftest-kinematics [--sim-axes ...]
 *
 * stdout line 1:  "PTY /dev/pts/N"  -- UART0 of the AVR, open it with pyserial (raw, any baud).
 * Then stdin/stdout is a line-oriented control channel to the ground truth (hil/emulator/README.md):
 *   state | button open|closed | block psi|theta on|off | link up|down | sense psi|theta ok|open|short|gain G
 *   | load psi|theta NM | stream HZ | info | quit
 * The emulator exits when stdin reaches EOF (the host went away).
 *
 * Plant per driven gimbal: L298N average voltage from the PWM duty (timer COM bits + OCR, or the
 * pin level when the timer is disconnected) and the IN pins, a DC motor (R, L, Ke = Kt, J,
 * viscous + Coulomb friction), a 1:548 worm gear that is not back-drivable (the gimbal moves only
 * when the motor turns; the gear's friction grows with the load it carries), optional backlash,
 * encoders 1440 counts/rev x4. The platform yaw phi follows from the patient's ankle closing the
 * chain (kinematics.c) and drives a 4096 counts/rev encoder. Each bridge's current flows through
 * its 0.5 ohm sense resistor while the bridge conducts; the RC filter's output feeds the ADC
 * (A0 psi, A1 theta) through simavr's ADC inputs (millivolts).
 *
 * The foot (--foot-rom): beyond its range of motion the tissues' passive moment
 * FOOT_M0_NM (exp(x / FOOT_X0_DEG) - 1) per joint (x = degrees past the ROM; the twin's law,
 * hil/twin/plant.py) reaches the gimbals through the chain's Jacobian (virtual work, central
 * differences of the joint angles in the gimbal angles) and the worm gear, which it cannot
 * back-drive: turning into it the motor delivers the load over the forward efficiency eta, backing
 * away from it the self-locking gear still needs load (1/eta - 2) of the motor.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>
#include <sys/mman.h>

#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>
#include <sim_time.h>
#include <sim_cycle_timers.h>
#include <avr_uart.h>
#include <avr_ioport.h>
#include <avr_extint.h>
#include <avr_adc.h>

#include "kinematics.h"

#define F_CPU 16000000UL
#define PLANT_DT_US 50
#define PLANT_CYCLES (F_CPU / 1000000UL * PLANT_DT_US)
#define POLL_CYCLES (F_CPU / 1000UL)         /* 1 ms: host I/O + real-time throttle */
#define MAX_BEHIND_S 0.02                    /* real-time mode: catch up at most this much (s) */

/* ATmega2560 data-space addresses (avr/iomxx0_1.h: _SFR_IO8(x) = x + 0x20) */
#define A_DDRA   0x21
#define A_PORTA  0x22
#define A_DDRE   0x2D
#define A_PORTE  0x2E
#define A_TCCR3A 0x90
#define A_OCR3AL 0x98
#define A_TCCR4A 0xA0
#define A_OCR4AL 0xA8
#define A_DDRH   0x101
#define A_PORTH  0x102

/* ---------------- plant parameters ---------------- */
typedef struct {
    double vs;          /* supply, V */
    double drop;        /* L298N bipolar drop, V */
    double R, L;        /* ohm, H */
    double K;           /* Ke = Kt, V s/rad = N m/A */
    double J;           /* motor side inertia (rotor + worm + reflected gimbal), kg m^2 */
    double b;           /* viscous, N m s/rad */
    double tc;          /* Coulomb friction (worm gear), N m */
    double N;           /* gear ratio */
    double eta;         /* forward efficiency of the worm driving a load (self-locking: < 0.5) */
} motor_par_t;

static const motor_par_t MOTOR = {
    .vs = 12.0, .drop = 1.4, .R = 4.0, .L = 1.5e-3, .K = 12.0 / 628.3,  /* 6000 rpm no-load @ 12 V */
    .J = 2.0e-6, .b = 1.0e-6, .tc = 4.0e-3, .N = 548.0, .eta = 0.4,
};

/* the current sense (hil/firmware/WIRING.md section 8; hil/twin/plant.py: the same constants) */
typedef struct {
    double r;           /* sense resistor, ohm: in series with the bridge while it conducts */
    double rc;          /* RC filter into A0/A1, s */
    double vref_mv;     /* the ADC's internal reference (REFS1:0 = 11), mV */
} sense_par_t;

static const sense_par_t SENSE = {.r = 0.5, .rc = 4.7e3 * 470e-9, .vref_mv = 2560};

/* the foot beyond its ROM (hil/twin/plant.py: the same constants and law) */
#define FOOT_M0_NM          1.0     /* scale of the passive joint moment beyond the ROM, N m */
#define FOOT_X0_DEG         1.0     /* ... which grows e-fold per this many degrees of excess */
#define FOOT_EXCESS_MAX_DEG 60.0    /* the excess is capped here in the law (no overflow) */
#define JAC_FD_RAD          1e-6    /* step of the Jacobian's central differences, rad */

typedef struct {
    double i, w, th;    /* current A, motor speed rad/s, motor angle rad */
    double q;           /* gimbal angle after backlash, rad */
    double v;           /* applied average terminal voltage, V */
    double load;        /* the foot's torque on this gimbal, N m (resisting only, see motor_step) */
    double ext;         /* test hook: a constant torque on the gimbal (a known weight), N m */
    double duty;        /* signed duty seen at the driver, -1..1 */
    int blocked;        /* mechanically jammed (test hook) */
    double sense_mv;    /* the RC filter's output, mV */
    int sense_mode;     /* test hook: 0 ok, 1 open (a broken wire reads 0), 2 short (full scale) */
    double sense_gain;  /* test hook: a sense that reads this fraction */
    uint32_t adc_mv;    /* what the ADC input last got */
    avr_irq_t *adc_irq;
} motor_t;

typedef struct {
    long emitted;       /* count whose quadrature state is on the pins */
    avr_irq_t *a, *b;
    char port;          /* port letter, for the external pull value */
    int bit_a, bit_b;
    int cpr;
} encoder_t;

static avr_t *avr;
static motor_t mot[2];
static encoder_t enc[3];
static ankle_t ankle;
static double phi_true;
static int foot_on;                   /* --foot-rom given */
static double foot_box[2][2];         /* (lo, hi) of alpha, beta (deg): the ROM as joint limits */
static double foot_m[2];              /* the tissues' moment on the joints (alpha, beta), N m */
static double backlash_rad;
static int button_open;
static avr_irq_t *stop_irq;
static int link_up = 1;
static double speed_target = 1.0;     /* 0 = free run */
static double stream_hz;
static uint64_t stream_next_cycle;

/* pty / UART */
static int pty_master = -1, pty_slave = -1;
static char pty_name[256];
static avr_irq_t *uart_in_irq;
static int uart_xon = 1;
static uint8_t rxq[4096];
static size_t rxq_len;
static uint8_t txq[8192];
static size_t txq_len;
static unsigned long tx_dropped;

/* stdin control */
static char line[512];
static size_t line_len;
static int quit_req;

/* pacing */
static struct timespec t_wall0;
static uint64_t cyc0;
static double speed_meas = 0.0;
static struct timespec t_win;
static uint64_t cyc_win;
static unsigned long lag_resets;
/* --clock-file: the simulated seconds, written every poll, for the host to schedule on (simavr
 * does not keep real time on a slow or loaded machine; the host then follows the board's time) */
static volatile double *clock_shm;

/* per-port external pull state (trap 2: keep simavr's pull value = plant value) */
typedef struct { char name; uint8_t mask, value; } ext_port_t;
static ext_port_t ext_ports[3] = {{'C', 0, 0}, {'D', 0, 0}, {'E', 0, 0}};

static double now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

static double ts_diff(struct timespec a, struct timespec b)
{
    return (a.tv_sec - b.tv_sec) + (a.tv_nsec - b.tv_nsec) * 1e-9;
}

static void quiet_logger(avr_t *a, const int level, const char *fmt, va_list ap)
{
    (void)a;
    if (level > LOG_ERROR) return;             /* drops the phase-correct PWM "UNSUPPORTED" spam */
    if (strstr(fmt, "UNSUPPORTED")) return;
    vfprintf(stderr, fmt, ap);
}

static void set_pin(char port, int bit, avr_irq_t *irq, int value)
{
    int k;
    for (k = 0; k < 3; k++) {
        if (ext_ports[k].name == port) {
            avr_ioport_external_t e;
            ext_ports[k].mask |= (uint8_t)(1u << bit);
            if (value) ext_ports[k].value |= (uint8_t)(1u << bit);
            else ext_ports[k].value &= (uint8_t)~(1u << bit);
            e.name = port; e.mask = ext_ports[k].mask; e.value = ext_ports[k].value;
            avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(port), &e);
        }
    }
    avr_raise_irq(irq, value ? 1 : 0);
}

/* quadrature: count c -> state index c mod 4 along 3 -> 1 -> 0 -> 2 (state = A<<1 | B), so count 0
 * idles both lines high (trap 1) and A leads B for increasing counts. */
static const int QSEQ[4] = {3, 1, 0, 2};

static void enc_put(encoder_t *e)
{
    int s = QSEQ[((e->emitted % 4) + 4) % 4];
    set_pin(e->port, e->bit_a, e->a, (s >> 1) & 1);
    set_pin(e->port, e->bit_b, e->b, s & 1);
}

static void enc_track(encoder_t *e, double angle_rad)
{
    long target = (long)floor(angle_rad / (2 * M_PI) * e->cpr + 0.5);
    if (target == e->emitted) return;
    e->emitted += target > e->emitted ? 1 : -1;   /* one edge per plant step (max 20k counts/s) */
    enc_put(e);
}

/* ---------------- plant ---------------- */
static double pwm_duty(uint16_t tccr, uint16_t ocr, int com_bit, uint16_t port, uint16_t ddr, int pbit)
{
    uint8_t a = avr->data[tccr];
    if (a & (1u << com_bit)) {
        unsigned v = avr->data[ocr] | (avr->data[ocr + 1] << 8);
        if (v > 255) v = 255;                       /* 8-bit phase-correct mode: TOP = 255 */
        return v / 255.0;
    }
    return ((avr->data[ddr] >> pbit) & 1) && ((avr->data[port] >> pbit) & 1) ? 1.0 : 0.0;
}

static void motor_step(motor_t *m, double duty, int in_a, int in_b, double dt)
{
    const motor_par_t *p = &MOTOR;
    double tau, acc, wn;
    int connected = duty > 0.0;
    double dir = (in_a && !in_b) ? 1.0 : (!in_a && in_b) ? -1.0 : 0.0;
    m->duty = duty * dir;
    m->v = duty * dir * (p->vs - (dir != 0 ? p->drop : 0));
    if (!connected) {
        m->i = 0;                                   /* driver off: motor open (coasting) */
    } else {                                        /* the sense resistor while the bridge conducts */
        double di = (m->v - (p->R + SENSE.r * duty) * m->i - p->K * m->w) / p->L;
        m->i += di * dt;                            /* L/R = 0.375 ms >> dt = 50 us */
    }
    tau = p->K * m->i;
    if (m->blocked) {
        m->w = 0;
    } else {
        double sg = m->w != 0.0 ? (m->w > 0 ? 1.0 : -1.0) : (tau > 0 ? 1.0 : -1.0);
        /* the foot's load at the motor; the worm cannot be back-driven and its friction grows with
         * the load: into the foot (against its push) the load over eta, away from it load (1/eta - 2) */
        double tl = m->load + m->ext;                       /* the foot's and a weight's */
        double lm = fabs(tl) / p->N, push = tl > 0 ? 1.0 : -1.0;
        double res = p->tc + (sg != push ? lm / p->eta : lm * (1.0 / p->eta - 2.0));
        if (!(m->w == 0.0 && fabs(tau) <= res)) {           /* else the self-locking gear holds */
            acc = (tau - sg * res - p->b * m->w) / p->J;
            wn = m->w + acc * dt;
            if (m->w != 0.0 && wn * m->w < 0) wn = 0.0;      /* stops at zero, then re-decides */
            m->w = wn;
        }
    }
    {   /* the sense: |i| through the resistor |duty| of the time, the RC filter, the ADC input (mV) */
        double in_mv = SENSE.r * duty * fabs(m->i) * 1000.0;
        uint32_t mv;
        m->sense_mv += (in_mv - m->sense_mv) * (dt / SENSE.rc);
        mv = m->sense_mode == 1 ? 0 : m->sense_mode == 2 ? (uint32_t)SENSE.vref_mv
                                                         : (uint32_t)lround(m->sense_mv * m->sense_gain);
        if (mv != m->adc_mv && m->adc_irq) {
            m->adc_mv = mv;
            avr_raise_irq(m->adc_irq, mv);
        }
    }
    m->th += m->w * dt;
    {
        /* worm gear: the gimbal only moves with the worm; backlash = dead band */
        double in = m->th / p->N;
        double h = backlash_rad / 2;
        if (in - m->q > h) m->q = in - h;
        else if (in - m->q < -h) m->q = in + h;
    }
}

/* the tissues' moment (N m, >= 0) against a joint excess_deg beyond its ROM */
static double passive_moment(double excess_deg)
{
    if (excess_deg <= 0.0) return 0.0;
    return FOOT_M0_NM * expm1(fmin(excess_deg, FOOT_EXCESS_MAX_DEG) / FOOT_X0_DEG);
}

/* the joint angles (deg) at gimbal angles (psi, theta) rad, solved from the current pose */
static void joints_at(double psi, double theta, double out[2])
{
    ankle_t a = ankle;
    ankle_phi(&a, psi, theta);
    out[0] = a.alpha * 180 / M_PI;
    out[1] = a.beta * 180 / M_PI;
}

/* after the chain is solved: the tissues' moments at (alpha, beta), and their torque on the
 * gimbals, tau = J^T m with J = d(alpha, beta)/d(psi, theta) by central differences */
static void foot_resist(void)
{
    double x[2] = {ankle.alpha * 180 / M_PI, ankle.beta * 180 / M_PI}, jac[2][2];
    int k, j;
    for (k = 0; k < 2; k++)
        foot_m[k] = passive_moment(foot_box[k][0] - x[k]) - passive_moment(x[k] - foot_box[k][1]);
    if (foot_m[0] == 0.0 && foot_m[1] == 0.0) {
        mot[0].load = mot[1].load = 0.0;
        return;
    }
    for (j = 0; j < 2; j++) {
        double hi[2], lo[2], dq[2] = {0, 0};
        dq[j] = JAC_FD_RAD;
        joints_at(mot[0].q + dq[0], mot[1].q + dq[1], hi);
        joints_at(mot[0].q - dq[0], mot[1].q - dq[1], lo);
        for (k = 0; k < 2; k++) jac[k][j] = (hi[k] - lo[k]) * (M_PI / 180) / (2 * JAC_FD_RAD);
    }
    for (j = 0; j < 2; j++) mot[j].load = jac[0][j] * foot_m[0] + jac[1][j] * foot_m[1];
}

/* the ROM (DF, PF, INV, EV, deg) as joint limits of this patient, with the twin's clinical signs
 * (ankle_ocp.model.clinical_signs_of, Rom.joint_limits_deg): dorsiflexion = s_df alpha raises a
 * point anterior of the heel, inversion = s_inv beta turns the sole (normal -Y) medially (-Z for
 * a right foot, +Z in the rig frame for a left one) */
static void foot_init(const double rom[4], int left)
{
    const double *T = ankle.T, *S = ankle.S;
    double s_df = T[2] * 100.0 > 0 ? 1.0 : -1.0;               /* (T x [100, 0, 0])_y */
    double s_inv = (left ? -S[0] : S[0]) > 0 ? 1.0 : -1.0;    /* (S x -e_y) . medial */
    double a0 = s_df * rom[0], a1 = -s_df * rom[1], b0 = s_inv * rom[2], b1 = -s_inv * rom[3];
    foot_box[0][0] = fmin(a0, a1); foot_box[0][1] = fmax(a0, a1);
    foot_box[1][0] = fmin(b0, b1); foot_box[1][1] = fmax(b0, b1);
    foot_on = 1;
}

static avr_cycle_count_t plant_cb(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param; (void)a;
    const double dt = PLANT_DT_US * 1e-6;
    uint8_t pa = avr->data[A_PORTA] & avr->data[A_DDRA];
    double d0 = pwm_duty(A_TCCR3A, A_OCR3AL, 7, A_PORTE, A_DDRE, 3);
    double d1 = pwm_duty(A_TCCR4A, A_OCR4AL, 7, A_PORTH, A_DDRH, 3);
    static int kin_div;
    motor_step(&mot[0], d0, pa & 1, (pa >> 1) & 1, dt);
    motor_step(&mot[1], d1, (pa >> 2) & 1, (pa >> 3) & 1, dt);
    if (++kin_div >= 5) {                       /* 4 kHz is plenty for the passive yaw */
        kin_div = 0;
        phi_true = ankle_phi(&ankle, mot[0].q, mot[1].q);
        if (foot_on) foot_resist();
    }
    enc_track(&enc[0], mot[0].q);
    enc_track(&enc[1], mot[1].q);
    enc_track(&enc[2], phi_true);
    return when + PLANT_CYCLES;
}

/* ---------------- UART bridge ---------------- */
static void uart_out_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    if (!link_up) return;
    if (txq_len < sizeof(txq)) txq[txq_len++] = (uint8_t)value;
    else tx_dropped++;
}

static void uart_xon_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)value; (void)param;
    uart_xon = 1;
}

static void uart_xoff_cb(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)value; (void)param;
    uart_xon = 0;
}

static void pty_io(void)
{
    uint8_t buf[512];
    ssize_t n;
    /* host -> AVR */
    while (rxq_len < sizeof(rxq) - sizeof(buf)) {
        n = read(pty_master, buf, sizeof(buf));
        if (n <= 0) break;
        if (link_up) {
            memcpy(rxq + rxq_len, buf, (size_t)n);
            rxq_len += (size_t)n;
        }
    }
    {
        size_t k = 0;
        while (k < rxq_len && uart_xon) {
            avr_raise_irq(uart_in_irq, rxq[k++]);
        }
        if (k) {
            memmove(rxq, rxq + k, rxq_len - k);
            rxq_len -= k;
        }
    }
    /* AVR -> host */
    if (txq_len) {
        n = write(pty_master, txq, txq_len);
        if (n > 0) {
            memmove(txq, txq + n, txq_len - (size_t)n);
            txq_len -= (size_t)n;
        } else if (n < 0 && errno == EAGAIN && txq_len > sizeof(txq) / 2) {
            tx_dropped += txq_len;                  /* nobody is reading: drop stale output */
            txq_len = 0;
        }
    }
}

/* ---------------- control channel ---------------- */
static double sim_time(void) { return (double)avr->cycle / F_CPU; }

static void print_state(void)
{
    printf("STATE t=%.6f psi=%.5f theta=%.5f phi=%.5f alpha=%.5f beta=%.5f "
           "v_psi=%.4f v_theta=%.4f i_psi=%.4f i_theta=%.4f w_psi=%.4f w_theta=%.4f "
           "duty_psi=%.4f duty_theta=%.4f enc_psi=%ld enc_theta=%ld enc_phi=%ld "
           "button=%s link=%s reachable=%d m_alpha=%.4f m_beta=%.4f load_psi=%.4f load_theta=%.4f "
           "sense_psi=%.3f sense_theta=%.3f speed=%.4f tx_dropped=%lu\n",
           sim_time(), mot[0].q * 180 / M_PI, mot[1].q * 180 / M_PI, phi_true * 180 / M_PI,
           ankle.alpha * 180 / M_PI, ankle.beta * 180 / M_PI,
           mot[0].v, mot[1].v, mot[0].i, mot[1].i,
           mot[0].w / MOTOR.N * 180 / M_PI, mot[1].w / MOTOR.N * 180 / M_PI,
           mot[0].duty, mot[1].duty, enc[0].emitted, enc[1].emitted, enc[2].emitted,
           button_open ? "open" : "closed", link_up ? "up" : "down", ankle.reachable,
           foot_m[0], foot_m[1], mot[0].load, mot[1].load, mot[0].sense_mv, mot[1].sense_mv, speed_meas, tx_dropped);
}

static void set_button(int open)
{
    button_open = open;
    set_pin('C', 7, stop_irq, open ? 1 : 0);       /* normally closed to GND: open = HIGH */
}

static void command(char *s)
{
    char a[64] = "", b[64] = "";
    double x;
    int n = sscanf(s, "%63s %63s", a, b);
    if (n < 1) return;
    if (!strcmp(a, "state")) {
        print_state();
    } else if (!strcmp(a, "button") && n == 2 && (!strcmp(b, "open") || !strcmp(b, "closed"))) {
        set_button(!strcmp(b, "open"));
        printf("OK button %s t=%.6f\n", b, sim_time());
    } else if (!strcmp(a, "block") && n >= 2) {
        char c[16] = "on";
        int k = !strcmp(b, "psi") ? 0 : !strcmp(b, "theta") ? 1 : -1;
        sscanf(s, "%*s %*s %15s", c);
        if (k < 0) { printf("ERR block psi|theta on|off\n"); return; }
        mot[k].blocked = !strcmp(c, "on");
        printf("OK block %s %s t=%.6f\n", b, mot[k].blocked ? "on" : "off", sim_time());
    } else if (!strcmp(a, "load") && n >= 2) {
        int k = !strcmp(b, "psi") ? 0 : !strcmp(b, "theta") ? 1 : -1;
        if (k < 0 || sscanf(s, "%*s %*s %lf", &x) != 1) { printf("ERR load psi|theta NM\n"); return; }
        mot[k].ext = x;
        printf("OK load %s %g t=%.6f\n", b, x, sim_time());
    } else if (!strcmp(a, "sense") && n >= 2) {
        char c[16] = "";
        int k = !strcmp(b, "psi") ? 0 : !strcmp(b, "theta") ? 1 : -1;
        sscanf(s, "%*s %*s %15s %lf", c, &x);
        if (k < 0 || (strcmp(c, "ok") && strcmp(c, "open") && strcmp(c, "short") && strcmp(c, "gain"))) {
            printf("ERR sense psi|theta ok|open|short|gain G\n"); return;
        }
        if (!strcmp(c, "gain")) mot[k].sense_gain = x;
        else { mot[k].sense_mode = !strcmp(c, "open") ? 1 : !strcmp(c, "short") ? 2 : 0; mot[k].sense_gain = 1.0; }
        printf("OK sense %s %s t=%.6f\n", b, c, sim_time());
    } else if (!strcmp(a, "link") && n == 2) {
        link_up = strcmp(b, "down") != 0;
        if (!link_up) { rxq_len = 0; txq_len = 0; }
        printf("OK link %s t=%.6f\n", link_up ? "up" : "down", sim_time());
    } else if (!strcmp(a, "stream") && n == 2 && sscanf(b, "%lf", &x) == 1) {
        stream_hz = x > 0 ? x : 0;
        stream_next_cycle = avr->cycle;
        printf("OK stream %g\n", stream_hz);
    } else if (!strcmp(a, "info")) {
        printf("INFO pty=%s f_cpu=%lu plant_dt_us=%d vs=%.2f drop=%.2f R=%.3f L=%.5f K=%.5f J=%.3g "
               "b=%.3g tc=%.4f N=%.0f eta=%.3f r_sense=%.3f rc=%.5f vref_mv=%.0f backlash_deg=%.4f "
               "axes=%.4f,%.4f,%.4f,%.4f speed_target=%.3f foot_box=",
               pty_name, F_CPU, PLANT_DT_US, MOTOR.vs, MOTOR.drop, MOTOR.R, MOTOR.L, MOTOR.K,
               MOTOR.J, MOTOR.b, MOTOR.tc, MOTOR.N, MOTOR.eta, SENSE.r, SENSE.rc, SENSE.vref_mv,
               backlash_rad * 180 / M_PI,
               atan2(ankle.T[1], hypot(ankle.T[0], ankle.T[2])) * 180 / M_PI,
               atan2(-ankle.T[2], ankle.T[0]) * 180 / M_PI,
               atan2(ankle.S[1], hypot(ankle.S[0], ankle.S[2])) * 180 / M_PI,
               atan2(-ankle.S[2], ankle.S[0]) * 180 / M_PI, speed_target);
        if (foot_on)       /* (lo, hi) of alpha, then of beta, deg */
            printf("%.4f,%.4f,%.4f,%.4f\n", foot_box[0][0], foot_box[0][1], foot_box[1][0], foot_box[1][1]);
        else
            printf("none\n");
    } else if (!strcmp(a, "quit")) {
        printf("OK quit\n");
        quit_req = 1;
    } else {
        printf("ERR unknown command: %s\n", s);
    }
}

static void stdin_io(void)
{
    char buf[256];
    struct pollfd pf = {.fd = 0, .events = POLLIN};
    while (poll(&pf, 1, 0) > 0) {
        ssize_t n, k;
        if (!(pf.revents & (POLLIN | POLLHUP))) break;
        n = read(0, buf, sizeof(buf));
        if (n <= 0) { quit_req = 1; return; }      /* EOF: the host went away */
        for (k = 0; k < n; k++) {
            if (buf[k] == '\n' || line_len == sizeof(line) - 1) {
                line[line_len] = 0;
                command(line);
                line_len = 0;
            } else if (buf[k] != '\r') {
                line[line_len++] = buf[k];
            }
        }
    }
}

static avr_cycle_count_t poll_cb(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a; (void)param;
    struct timespec now;
    if (clock_shm) *clock_shm = (double)avr->cycle / F_CPU;
    pty_io();
    stdin_io();
    if (stream_hz > 0 && avr->cycle >= stream_next_cycle) {
        print_state();
        stream_next_cycle += (uint64_t)(F_CPU / stream_hz);
    }
    clock_gettime(CLOCK_MONOTONIC, &now);
    if (speed_target > 0) {
        double sim = (double)(avr->cycle - cyc0) / F_CPU / speed_target;
        double wall = ts_diff(now, t_wall0);
        if (sim > wall) {
            double d = sim - wall;
            struct timespec ts = {.tv_sec = (time_t)d, .tv_nsec = (long)((d - (time_t)d) * 1e9)};
            nanosleep(&ts, NULL);
        } else if (wall - sim > MAX_BEHIND_S) {
            /* behind (the OS or the host stalled us): drop the deficit instead of racing to catch up.
             * Racing runs emulated time several times faster than the wall clock, so the host's
             * frames, spaced in wall time, arrive far apart in the firmware's time: a 250 ms race
             * turned 20-40 ms heartbeat spacing into more than the 200 ms communication watchdog,
             * which latched WATCHDOG and cut the motors mid-acquisition on a loaded machine. */
            t_wall0 = now;
            cyc0 = avr->cycle;
            lag_resets++;
        }
    }
    {
        double w = ts_diff(now, t_win);
        if (w >= 0.5) {
            speed_meas = (double)(avr->cycle - cyc_win) / F_CPU / w;
            t_win = now;
            cyc_win = avr->cycle;
        }
    }
    return when + POLL_CYCLES;
}

/* ---------------- setup ---------------- */
static void parse_axes(const char *s, double ax[4])
{
    if (sscanf(s, "%lf,%lf,%lf,%lf", &ax[0], &ax[1], &ax[2], &ax[3]) != 4) {
        fprintf(stderr, "ankle_emu: --sim-axes wants TZ,TY,PZ,PY in degrees, got '%s'\n", s);
        exit(2);
    }
}

static void usage(void)
{
    fprintf(stderr, "usage: ankle_emu FIRMWARE.elf [--sim-axes TZ,TY,PZ,PY] [--backlash-deg B] "
                    "[--speed X (0 = free run)] [--start-deg PSI,THETA] [--foot-rom DF,PF,INV,EV] [--side right|left]\n"
                    "       [--clock-file PATH]\n"
                    "       ankle_emu --selftest-kinematics [--sim-axes ...]\n");
    exit(2);
}

static void open_clock_file(const char *path)
{
    int fd = open(path, O_RDWR | O_CREAT, 0600);
    void *m;
    if (fd < 0 || ftruncate(fd, sizeof(double)) != 0) {
        fprintf(stderr, "ankle_emu: --clock-file %s: %s\n", path, strerror(errno));
        exit(2);
    }
    m = mmap(NULL, sizeof(double), PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    close(fd);
    if (m == MAP_FAILED) {
        fprintf(stderr, "ankle_emu: --clock-file %s: mmap: %s\n", path, strerror(errno));
        exit(2);
    }
    clock_shm = m;
    *clock_shm = 0.0;
}

static void parse_rom(const char *s, double rom[4])
{
    int k;
    if (sscanf(s, "%lf,%lf,%lf,%lf", &rom[0], &rom[1], &rom[2], &rom[3]) != 4) {
        fprintf(stderr, "ankle_emu: --foot-rom wants DF,PF,INV,EV in degrees, got '%s'\n", s);
        exit(2);
    }
    for (k = 0; k < 4; k++)
        if (!(rom[k] > 0 && rom[k] <= 90)) {
            fprintf(stderr, "ankle_emu: --foot-rom angles must be in (0, 90] degrees, got '%s'\n", s);
            exit(2);
        }
}

int main(int argc, char **argv)
{
    const char *elf = NULL;
    double axes[4] = {10, 79, 42, 22};
    double start_deg[2] = {0, 0};     /* where the plant stands at power-up (the firmware counts from 0 there) */
    double rom[4];
    int selftest = 0, i, with_rom = 0, left = 0;
    elf_firmware_t fw;
    struct termios tio;

    for (i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--sim-axes") && i + 1 < argc) parse_axes(argv[++i], axes);
        else if (!strcmp(argv[i], "--backlash-deg") && i + 1 < argc) backlash_rad = atof(argv[++i]) * M_PI / 180;
        else if (!strcmp(argv[i], "--speed") && i + 1 < argc) speed_target = atof(argv[++i]);
        else if (!strcmp(argv[i], "--start-deg") && i + 1 < argc) {
            if (sscanf(argv[++i], "%lf,%lf", &start_deg[0], &start_deg[1]) != 2) usage();
        }
        else if (!strcmp(argv[i], "--foot-rom") && i + 1 < argc) { parse_rom(argv[++i], rom); with_rom = 1; }
        else if (!strcmp(argv[i], "--side") && i + 1 < argc) {
            i++;
            if (strcmp(argv[i], "right") && strcmp(argv[i], "left")) usage();
            left = !strcmp(argv[i], "left");
        }
        else if (!strcmp(argv[i], "--clock-file") && i + 1 < argc) open_clock_file(argv[++i]);
        else if (!strcmp(argv[i], "--selftest-kinematics")) selftest = 1;
        else if (argv[i][0] == '-') usage();
        else elf = argv[i];
    }
    ankle_init(&ankle, axes[0], axes[1], axes[2], axes[3]);
    for (i = 0; i < 2; i++) {
        mot[i].q = start_deg[i] * M_PI / 180;
        mot[i].th = mot[i].q * MOTOR.N;
    }
    phi_true = ankle_phi(&ankle, mot[0].q, mot[1].q);
    if (with_rom) {
        foot_init(rom, left);
        foot_resist();
    }
    if (selftest) {
        /* one line per pose, each solved from the neutral pose: psi theta phi alpha beta (deg) */
        const double poses[][2] = {{-10, -10}, {-10, 10}, {10, -10}, {10, 10}, {5, 0}, {0, -5}};
        for (i = 0; i < 6; i++) {
            ankle_t a;
            double phi;
            ankle_init(&a, axes[0], axes[1], axes[2], axes[3]);
            phi = ankle_phi(&a, poses[i][0] * M_PI / 180, poses[i][1] * M_PI / 180);
            printf("%g %g %.6f %.6f %.6f %d\n", poses[i][0], poses[i][1], phi * 180 / M_PI,
                   a.alpha * 180 / M_PI, a.beta * 180 / M_PI, a.reachable);
        }
        return 0;
    }
    if (!elf) usage();
    setvbuf(stdout, NULL, _IOLBF, 0);
    signal(SIGPIPE, SIG_IGN);

    avr_global_logger_set(quiet_logger);          /* all simavr messages go to stderr */
    memset(&fw, 0, sizeof(fw));
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "ankle_emu: cannot read firmware %s\n", elf);
        return 1;
    }
    strcpy(fw.mmcu, "atmega2560");                  /* Arduino ELFs carry no .mmcu section */
    fw.frequency = F_CPU;
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) { fprintf(stderr, "ankle_emu: simavr has no atmega2560\n"); return 1; }
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->log = LOG_ERROR;

    /* pty for UART0 */
    if (openpty(&pty_master, &pty_slave, pty_name, NULL, NULL) < 0) { perror("openpty"); return 1; }
    tcgetattr(pty_slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(pty_slave, TCSANOW, &tio);
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    /* pty_slave stays open so reads on the master never see EIO while the host reconnects */

    {
        uint32_t flags = 0;
        avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
        flags &= ~(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
        avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_cb, NULL);
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon_cb, NULL);
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff_cb, NULL);
        uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    }

    /* encoders: psi PE4/PE5 (INT4/5), theta PD0/PD1 (INT0/1), phi PD2/PD3 (INT2/3) */
    {
        const struct { char port; int a, b, cpr; } E[3] = {{'E', 4, 5, 1440}, {'D', 0, 1, 1440}, {'D', 2, 3, 4096}};
        for (i = 0; i < 3; i++) {
            enc[i].port = E[i].port; enc[i].bit_a = E[i].a; enc[i].bit_b = E[i].b; enc[i].cpr = E[i].cpr;
            enc[i].a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(E[i].port), E[i].a);
            enc[i].b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(E[i].port), E[i].b);
            enc[i].emitted = (long)floor((i < 2 ? mot[i].q : phi_true) / (2 * M_PI) * enc[i].cpr + 0.5);
            enc_put(&enc[i]);                        /* the pins' state at power-up: no edges to count */
        }
        for (i = 0; i < 6; i++) avr_extint_set_strict_lvl_trig(avr, i, 0);   /* trap 1 */
    }
    stop_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 7);
    set_button(0);
    for (i = 0; i < 2; i++) {                        /* current senses: A0 (psi), A1 (theta) */
        mot[i].sense_gain = 1.0;
        mot[i].adc_irq = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + i);
        avr_raise_irq(mot[i].adc_irq, 0);
    }
    avr->avcc = avr->vcc = 5000;                     /* (the firmware uses the internal 2.56 V reference) */

    avr_cycle_timer_register(avr, PLANT_CYCLES, plant_cb, NULL);
    avr_cycle_timer_register(avr, POLL_CYCLES, poll_cb, NULL);

    printf("PTY %s\n", pty_name);
    fflush(stdout);

    clock_gettime(CLOCK_MONOTONIC, &t_wall0);
    t_win = t_wall0;
    cyc0 = cyc_win = avr->cycle;
    (void)now_s;
    while (!quit_req) {
        int st = avr_run(avr);
        if (st == cpu_Done || st == cpu_Crashed) {
            fprintf(stderr, "ankle_emu: AVR stopped (state %d) at pc 0x%x\n", st, avr->pc);
            break;
        }
    }
    avr_terminate(avr);
    return 0;
}
