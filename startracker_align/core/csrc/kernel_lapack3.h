/*
 * kernel_lapack3.h -- numpy's 3 x 3 np.linalg.solve reproduced bit for bit (OpenBLAS dgesv on
 * x86-64: getf2 with partial pivoting + two trsv, on numpy's column-major copy), shared by
 * _polytope_c.c (vertex solves, its det3) and _pairs_c.c (the GLS update). Checked against
 * np.linalg.solve by test_kernel_polytope (solve3) and test_kernel_pairs (gls_assimilate).
 */
#ifndef STARTRACKER_ALIGN_KERNEL_LAPACK3_H
#define STARTRACKER_ALIGN_KERNEL_LAPACK3_H

#include <float.h>
#include <math.h>

/* LU of the row-major 3 x 3 `m` as OpenBLAS getf2 does it on numpy's column-major copy:
 * c[col][row], partial pivoting by the first maximal |entry|, multipliers scaled by the
 * reciprocal pivot. Returns LAPACK's info (0, or 1 + the first zero pivot). */
static inline int lu3(const double *m, double c[3][3], int piv[2])
{
    int info = 0;
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            c[j][i] = m[3 * i + j];
        }
    }
    /* column 0 */
    int p = 0;
    double best = fabs(c[0][0]);
    for (int i = 1; i < 3; i++) {
        if (fabs(c[0][i]) > best) {
            best = fabs(c[0][i]);
            p = i;
        }
    }
    piv[0] = p;
    double t = c[0][p];
    if (t != 0.0) {
        if (fabs(t) >= DBL_MIN) {
            double r = 1.0 / t;
            if (p != 0) {
                double s = c[0][0];
                c[0][0] = c[0][p];
                c[0][p] = s;
            }
            c[0][1] *= r;
            c[0][2] *= r;
        }
    } else {
        info = 1;
    }
    /* column 1 */
    if (piv[0] != 0) {
        double s = c[1][0];
        c[1][0] = c[1][piv[0]];
        c[1][piv[0]] = s;
    }
    {
        double t0 = c[0][1] * c[1][0];
        double t1 = c[0][2] * c[1][0];
        c[1][1] = c[1][1] - t0;
        c[1][2] = c[1][2] - t1;
    }
    p = fabs(c[1][2]) > fabs(c[1][1]) ? 2 : 1;
    piv[1] = p;
    t = c[1][p];
    if (t != 0.0) {
        if (fabs(t) >= DBL_MIN) {
            double r = 1.0 / t;
            if (p != 1) {
                for (int k = 0; k < 2; k++) {
                    double s = c[k][1];
                    c[k][1] = c[k][2];
                    c[k][2] = s;
                }
            }
            c[1][2] *= r;
        }
    } else if (!info) {
        info = 2;
    }
    /* column 2 */
    for (int i = 0; i < 2; i++) {
        int ip = piv[i];
        if (ip != i) {
            double s = c[2][i];
            c[2][i] = c[2][ip];
            c[2][ip] = s;
        }
    }
    {
        double d = c[0][1] * c[2][0];
        c[2][1] = c[2][1] - d;
        double g = fma(c[1][2], c[2][1], c[0][2] * c[2][0]);
        c[2][2] = c[2][2] - g;
    }
    if (c[2][2] == 0.0 && !info) {
        info = 3;
    }
    return info;
}

/* np.linalg.solve of one 3 x 3 system (dgesv after lu3: row swaps, unit-lower then upper
 * trsv by axpy). */
static inline void solve3(double c[3][3], const int piv[2], const double *rhs, double *x)
{
    double b[3] = {rhs[0], rhs[1], rhs[2]};
    for (int i = 0; i < 2; i++) {
        int ip = piv[i];
        if (ip != i) {
            double s = b[i];
            b[i] = b[ip];
            b[ip] = s;
        }
    }
    b[1] = fma(-b[0], c[0][1], b[1]);
    b[2] = fma(-b[0], c[0][2], b[2]);
    b[2] = fma(-b[1], c[1][2], b[2]);
    b[2] /= c[2][2];
    b[0] = fma(-b[2], c[2][0], b[0]);
    b[1] = fma(-b[2], c[2][1], b[1]);
    b[1] /= c[1][1];
    b[0] = fma(-b[1], c[1][0], b[0]);
    b[0] /= c[0][0];
    x[0] = b[0];
    x[1] = b[1];
    x[2] = b[2];
}

#endif /* STARTRACKER_ALIGN_KERNEL_LAPACK3_H */
