/* config.h -- tunables of the ankle rig firmware. Units: encoder counts, ms, PWM duty 0..255. */
#ifndef ANKLE_RIG_CONFIG_H
#define ANKLE_RIG_CONFIG_H

#define FW_VERSION_MAJOR 0
#define FW_VERSION_MINOR 8
#define FW_VERSION_PATCH 1

#define HOST_BAUD 250000UL

#define CPR_PSI    1440     /* 360 pulses x4 per gimbal revolution: 4 counts/deg */
#define CPR_THETA  1440
#define CPR_PHI    4096     /* 1024 pulses x4 */

#define CONTROL_RATE_HZ   1000
#define SETPOINT_RATE_HZ   100   /* nominal host stream rate; SETPOINT duration 0 = 1/rate */
#define TELEMETRY_RATE_HZ  100   /* default; SET_TELEMETRY_RATE accepts MIN..MAX below */
#define TELEMETRY_MIN_HZ    10
#define TELEMETRY_MAX_HZ   200
#define SETPOINT_MAX_MS  60000   /* longest SETPOINT duration (NACK bad_value beyond) */
#define MAX_ABS_CDEG     18000   /* |angle| in SETPOINT / SET_BOUNDS beyond 180 deg: NACK limit */

/* Safety limits (independent of the host). Setpoints outside are refused (NACK). */
#define LIMIT_MIN_COUNTS  (-160)  /* -40 deg */
#define LIMIT_MAX_COUNTS  ( 160)  /* +40 deg */
#define HARD_LIMIT_COUNTS ( 180)  /* |measured| beyond +-45 deg latches a limit fault */
#define VMAX_COUNTS_S      180    /* 45 deg/s: faster setpoint steps are refused; the
                                     interpolated command is also rate-limited to this */
#define CATCHUP_GAIN_PCT   100    /* a late or bunched stream: the reference catches up at most at
                                     the stream's own speed ... */
#define CATCHUP_FLOOR_COUNTS_S 4  /* ... plus 1 deg/s (hp_ramp_len), not at VMAX */
#define AMAX_COUNTS_S2     720    /* 180 deg/s^2: acceleration limit of the interpolated (1 kHz)
                                     command, whatever the host streams (see PROTOCOL.md).
                                     A patient-safety figure, 3x the planners' default of
                                     60 deg/s^2 and far under what the motors can do unloaded
                                     (~2600 deg/s^2 at the gimbal) */
#define BOUNDS_TOL_COUNTS    4    /* measured position beyond the session bounds (SET_BOUNDS) by
                                     more than this (1 deg) while enabled -> fault */
#define WATCHDOG_MS        200    /* no valid frame for this long while enabled -> fault */
#define STALL_DUTY         200    /* |duty| at or above this ... */
#define STALL_MS           400    /* ... with no encoder count change for this long -> fault */

/* PID position controller per gimbal (error in counts, output in duty) */
#define PID_KP        30.0f    /* duty per count */
#define PID_KI       300.0f    /* duty per count-second */
#define PID_KD         0.15f   /* duty per (count/s), on the filtered measured velocity */
#define PID_KFF        1.15f   /* duty per (count/s) of commanded velocity (feed-forward) */
#define PID_I_LIMIT   120.0f   /* |integral term| limit (duty) */
#define DUTY_MAX       245     /* output limit */
#define VEL_FILTER     0.2f    /* first-order filter coefficient of the velocity estimate */
#define IN_POSITION_COUNTS 0.5f /* command at rest and |error| <= this: motor off, integral reset
                                   (the worm gear is self-locking, so holding needs no torque) */


/* Motor-current sensing (WIRING.md section 8): each L298N bridge's SENSE pin to GND through a
 * 0.5 ohm resistor, an RC filter (4.7 kOhm, 470 nF) into A0 (psi) / A1 (theta), the ADC on its
 * internal 2.56 V reference, sampled alternately ~4.8 kHz per channel. See PROTOCOL.md "Current limit". */
#define SENSE_MA_PER_LSB        5   /* 2560 mV / 1024 LSB / 0.5 ohm */
#define CURRENT_CEILING_MA   1500   /* SET_BOUNDS refuses a current limit above this (NACK limit) */
#define CURRENT_DUTY_MIN       32   /* motor current = bridge current / max(|duty|, this)/255 */
#define CURRENT_FILTER_SHIFT    2   /* both filtered by x += (new - x) >> this every ms (3.5 ms) */
#define CAP_DOWN                3   /* over the limit the limiter's duty cap falls this much per ms, */
#define CAP_UP                  1   /* ... under it rises this much per ms (up to DUTY_MAX) */
/* The brake (PROTOCOL.md "Current limit" step 2): a gimbal driven into the foot sees its current
 * rise steeply, and the drive's inertia would carry the foot past the limit's moment; the brake
 * caps the drive before the limit. The margin e to the limit, also filtered slower (es): */
#define BRAKE_FROM_16THS        7   /* es above 7/16 of the limit, */
#define BRAKE_SLOW_SHIFT        4   /* es += (e - es) >> this every ms (15.5 ms), */
#define BRAKE_LEAD              4   /* e + this x (e - es) > 0 (the margin ~48 ms ahead at a steady rise), */
#define BRAKE_STILL_MS         60   /* the gimbal moving (a count at most this many ms apart) ... */
#define BRAKE_MOVING_MS        50   /* ... this long (a motor breaking free from rest is not braked), */
#define BRAKE_ACCEL_Q16       600   /* ... and its command not accelerating (|v| over its es-like filter by */
                                    /* more than this, counts x 65536 a tick: a steady 150 deg/s^2) as long, */
#define BRAKE_LAG_COUNTS        2   /* ... and the gimbal within this many counts of its command, */
#define BRAKE_FREE_COUNTS       2   /* ... or further behind but not yet this many counts on since it was (one that
                                       counts on behind its command is catching up: its current is its own
                                       acceleration's, and braking it again and again would keep it behind until
                                       the tracking check stops it; one the foot holds makes no count): */
#define BRAKE_DOWN             16   /* the brake's cap falls this much per ms, */
#define BRAKE_UP                4   /* ... and rises back this much per ms once not braking */
#define HALT_MS                20   /* held back: over the limit, or with no count this long demanding more than the cap, */
#define HELD_STILL_MS          60   /* ... or with no count this long drawing above 6/8 of the limit and above */
#define HELD_FROM_8THS          6   /* HELD_MIN_MA (the foot holds it: a free gimbal drawing 0.6 A accelerates */
#define HELD_MIN_MA           600   /* at ~360 deg/s^2 and counts within ~40 ms; breaking away it draws <~0.55 A), */
#define OVERLOAD_MS            40   /* ... this long -> back-off */
#define BACKOFF_COUNTS_S       20   /* back-off: that gimbal's command reverses at 5 deg/s ... */
#define BACKOFF_MIN_COUNTS     12   /* ... for at least 3 deg measured and until under the limit, */
#define BACKOFF_MAX_MS       3000   /* ... at most this long; then overload latched, motors off */
#define SENSE_SETTLE_MS        10   /* motors off and the gimbal still this long: the RC has settled */
#define SENSE_CAL_MS           32   /* ... this long (the offset averaged since SETTLE): ENABLE may calibrate */
#define SENSE_OFFSET_MAX_LSB   10   /* the reading at rest may be at most 50 mA (else NACK sense) */
#define SENSE_CHECK_DUTY       60   /* driven at |duty| >= this (past the ~20/255 dead band), a motor */
#define SENSE_MIN_MA           60   /* draws its friction current (~200 mA); reading less than this ... */
#define SENSE_LOW_MS          200   /* ... for this many driven ms more than reading more: sense fault */
#define SENSE_SAT_LSB        1020   /* every sample at full scale (5.1 A) ... */
#define SENSE_SAT_MS            5   /* ... this long: sense fault (a short, wrong wiring) */
#define SENSE_IDLE_MAX_MA      50   /* off for SENSE_CAL_MS, a motor reading more: sense fault */

#endif
