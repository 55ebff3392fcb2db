/*
 * kernel_rotations.h -- the rotation formulas of core/rotations.py in C, for every kernel: the
 * one place the C side spells a quaternion convention (x, y, z, w order, Hamilton product,
 * active rotations, docs/conventions.md). Each function is the numpy function of the same name
 * on one vector, operation for operation (the kernels' equivalence tests check the results).
 */
#ifndef STARTRACKER_ALIGN_KERNEL_ROTATIONS_H
#define STARTRACKER_ALIGN_KERNEL_ROTATIONS_H

#include <math.h>

/* rotvec_to_quat: (sin(a/2) t/a, cos(a/2)), series for sin(a/2)/a below a = 1e-6. */
static inline void rotvec_to_quat(const double t[3], double q[4])
{
    double a = sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]);
    double k = a < 1e-6 ? 0.5 - a * a / 48.0 : sin(0.5 * a) / a;
    q[0] = k * t[0];
    q[1] = k * t[1];
    q[2] = k * t[2];
    q[3] = cos(0.5 * a);
}

/* quat_to_matrix (x, y, z, w), row-major 3x3. */
static inline void quat_to_matrix(const double q[4], double r[9])
{
    double x = q[0], y = q[1], z = q[2], w = q[3];
    r[0] = 1 - 2 * (y * y + z * z);
    r[1] = 2 * (x * y - z * w);
    r[2] = 2 * (x * z + y * w);
    r[3] = 2 * (x * y + z * w);
    r[4] = 1 - 2 * (x * x + z * z);
    r[5] = 2 * (y * z - x * w);
    r[6] = 2 * (x * z - y * w);
    r[7] = 2 * (y * z + x * w);
    r[8] = 1 - 2 * (x * x + y * y);
}

/* Hamilton product p o q (x, y, z, w). */
static inline void quat_multiply(const double p[4], const double q[4], double out[4])
{
    double x1 = p[0], y1 = p[1], z1 = p[2], w1 = p[3];
    double x2 = q[0], y2 = q[1], z2 = q[2], w2 = q[3];
    out[0] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2;
    out[1] = w1 * y2 + y1 * w2 + z1 * x2 - x1 * z2;
    out[2] = w1 * z2 + z1 * w2 + x1 * y2 - y1 * x2;
    out[3] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2;
}

/* c = a b, 3x3 row-major. */
static inline void mat3_mul(const double a[9], const double b[9], double c[9])
{
    for (int r = 0; r < 3; r++) {
        for (int k = 0; k < 3; k++) {
            c[3 * r + k] = a[3 * r] * b[k] + a[3 * r + 1] * b[3 + k] + a[3 * r + 2] * b[6 + k];
        }
    }
}

/* left_jacobian: I + c1 [t]x + c2 [t]x^2, the series below |t| = 1e-5. */
static inline void left_jacobian(const double t[3], double j[9])
{
    double a = sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]);
    double c1, c2;
    if (a < 1e-5) {
        c1 = 0.5 - a * a / 24.0;
        c2 = 1.0 / 6.0 - a * a / 120.0;
    } else {
        c1 = (1.0 - cos(a)) / (a * a);
        c2 = (a - sin(a)) / (a * a * a);
    }
    double k[9] = {0.0, -t[2], t[1], t[2], 0.0, -t[0], -t[1], t[0], 0.0};
    double k2[9];
    mat3_mul(k, k, k2);
    for (int e = 0; e < 9; e++) {
        j[e] = (e % 4 == 0 ? 1.0 : 0.0) + c1 * k[e] + c2 * k2[e];
    }
}

/* rotvec_to_matrix: Exp([t]x) = R(rotvec_to_quat(t)). */
static inline void rotvec_to_matrix(const double t[3], double r[9])
{
    double q[4];
    rotvec_to_quat(t, q);
    quat_to_matrix(q, r);
}

#endif /* STARTRACKER_ALIGN_KERNEL_ROTATIONS_H */
