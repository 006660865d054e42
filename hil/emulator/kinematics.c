/* kinematics.c -- see kinematics.h */
#include <math.h>
#include "kinematics.h"

#define D2R (M_PI / 180.0)

static double dot(const double a[3], const double b[3]) { return a[0]*b[0] + a[1]*b[1] + a[2]*b[2]; }
static void cross(const double a[3], const double b[3], double c[3])
{
    c[0] = a[1]*b[2] - a[2]*b[1];
    c[1] = a[2]*b[0] - a[0]*b[2];
    c[2] = a[0]*b[1] - a[1]*b[0];
}

static void unit_axis(double z, double y, double v[3])
{
    v[0] = cos(z) * cos(y);
    v[1] = sin(z);
    v[2] = -cos(z) * sin(y);
}

/* rotation by angle a about unit axis u (Rodrigues) */
static void rot(const double u[3], double a, double R[3][3])
{
    double c = cos(a), s = sin(a), v = 1.0 - c;
    R[0][0] = c + u[0]*u[0]*v;       R[0][1] = u[0]*u[1]*v - u[2]*s; R[0][2] = u[0]*u[2]*v + u[1]*s;
    R[1][0] = u[1]*u[0]*v + u[2]*s;  R[1][1] = c + u[1]*u[1]*v;      R[1][2] = u[1]*u[2]*v - u[0]*s;
    R[2][0] = u[2]*u[0]*v - u[1]*s;  R[2][1] = u[2]*u[1]*v + u[0]*s; R[2][2] = c + u[2]*u[2]*v;
}

static void matmul(double A[3][3], double B[3][3], double C[3][3])
{
    int i, j, k;
    for (i = 0; i < 3; i++)
        for (j = 0; j < 3; j++) {
            C[i][j] = 0;
            for (k = 0; k < 3; k++) C[i][j] += A[i][k] * B[k][j];
        }
}

/* angle that rotates p into q about unit axis w (Paden-Kahan subproblem 1) */
static double sub1(const double w[3], const double p[3], const double q[3])
{
    double pp[3], qq[3], c[3];
    double wp = dot(w, p), wq = dot(w, q);
    int i;
    for (i = 0; i < 3; i++) { pp[i] = p[i] - w[i]*wp; qq[i] = q[i] - w[i]*wq; }
    cross(pp, qq, c);
    return atan2(dot(w, c), dot(pp, qq));
}

static double wrap(double a) { return atan2(sin(a), cos(a)); }

void ankle_init(ankle_t *a, double tz, double ty, double pz, double py)
{
    unit_axis(tz * D2R, ty * D2R, a->T);
    unit_axis(pz * D2R, py * D2R, a->S);
    a->alpha = a->beta = 0;
    a->reachable = 1;
}

double ankle_phi(ankle_t *a, double psi, double theta)
{
    const double p[3] = {0, 1, 0};
    double q[3] = {-sin(psi) * cos(theta), cos(psi) * cos(theta), sin(theta)};
    double ts = dot(a->T, a->S), den = ts * ts - 1.0;
    double A = (ts * dot(a->S, p) - dot(a->T, q)) / den;
    double B = (ts * dot(a->T, q) - dot(a->S, p)) / den;
    double TxS[3], n2, g2, best_d = 1e30, best_a = 0, best_b = 0;
    int k, i;
    cross(a->T, a->S, TxS);
    n2 = dot(TxS, TxS);
    g2 = (dot(p, p) - A*A - B*B - 2*A*B*ts) / n2;
    a->reachable = g2 >= 0;
    if (g2 < 0) g2 = 0;
    for (k = -1; k <= 1; k += 2) {
        double g = k * sqrt(g2), z[3], al, be, d;
        for (i = 0; i < 3; i++) z[i] = A * a->T[i] + B * a->S[i] + g * TxS[i];
        be = sub1(a->S, p, z);
        al = sub1(a->T, z, q);
        d = fabs(wrap(al - a->alpha)) + fabs(wrap(be - a->beta));
        if (d < best_d) { best_d = d; best_a = al; best_b = be; }
    }
    a->alpha = best_a;
    a->beta = best_b;
    {
        double RT[3][3], RS[3][3], RF[3][3], RZ[3][3], RX[3][3], G[3][3], M[3][3];
        const double ez[3] = {0, 0, 1}, ex[3] = {1, 0, 0};
        int r, c;
        rot(a->T, best_a, RT);
        rot(a->S, best_b, RS);
        matmul(RT, RS, RF);
        rot(ez, psi, RZ);
        rot(ex, theta, RX);
        matmul(RZ, RX, G);
        /* M = G^T RF */
        for (r = 0; r < 3; r++)
            for (c = 0; c < 3; c++)
                M[r][c] = G[0][r]*RF[0][c] + G[1][r]*RF[1][c] + G[2][r]*RF[2][c];
        return atan2(M[0][2], M[0][0]);
    }
}
