/* kinematics.h -- closed chain of the simulated patient's ankle on the gimbal rig.
 *
 *   R(T, alpha) R(S, beta) = Rz(psi) Rx(theta) Ry(phi)
 *   T = [cos tz cos ty, sin tz, -cos tz sin ty], S likewise with (pz, py)  (hil/emulator/README.md)
 *
 * Given the gimbal angles (psi, theta) the platform yaw phi is passive: the foot's Y axis must be
 * u = Rz(psi) Rx(theta) e_y; (alpha, beta) solve R(T,a) R(S,b) e_y = u (Paden-Kahan
 * subproblem 2, the solution nearest the previous pose), then
 * M = (Rz(psi)Rx(theta))^T R(T,a) R(S,b) and phi = atan2(M[0][2], M[0][0]).
 */
#ifndef ANKLE_KINEMATICS_H
#define ANKLE_KINEMATICS_H

typedef struct {
    double T[3], S[3];      /* unit axes */
    double alpha, beta;     /* current joint angles (rad), used to pick the nearest solution */
    int reachable;          /* 0 if the last pose had no exact solution (gamma^2 < 0, clamped) */
} ankle_t;

/* axes in degrees: tz, ty (TTJ), pz, py (STJ) */
void ankle_init(ankle_t *a, double tz_deg, double ty_deg, double pz_deg, double py_deg);
/* psi, theta in radians; returns phi (radians) and updates a->alpha, a->beta. */
double ankle_phi(ankle_t *a, double psi, double theta);

#endif
