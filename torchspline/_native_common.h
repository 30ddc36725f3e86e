/* 3-vector and 3 x 3 helpers shared by the C sources of torchspline._native (row-major matrices). */
#ifndef TORCHSPLINE_NATIVE_COMMON_H
#define TORCHSPLINE_NATIVE_COMMON_H

#include <math.h>
#include <stdint.h>
#include <string.h>

/* Four doubles in one vector register (GCC's and clang's vector extension): the Gauss-Newton sums'
 * tiles (_native_normal.c) and the reverse sweep's rows (_native_kernels.c). */
typedef double v4 __attribute__((vector_size(32)));

/* out = r v. */
static inline void mat_vec3(const double *r, const double *v, double *out) {
    for (int i = 0; i < 3; i++) out[i] = r[i * 3] * v[0] + r[i * 3 + 1] * v[1] + r[i * 3 + 2] * v[2];
}

/* out = r^T v. */
static inline void mat_t_vec3(const double *r, const double *v, double *out) {
    for (int i = 0; i < 3; i++) out[i] = r[i] * v[0] + r[3 + i] * v[1] + r[6 + i] * v[2];
}

/* c = a x b. */
static inline void cross(const double *a, const double *b, double *c) {
    c[0] = a[1] * b[2] - a[2] * b[1];
    c[1] = a[2] * b[0] - a[0] * b[2];
    c[2] = a[0] * b[1] - a[1] * b[0];
}

/* c = a b for row-major 3 x 3 matrices. */
static inline void mul33(const double *a, const double *b, double *c) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) c[i * 3 + j] = a[i * 3] * b[j] + a[i * 3 + 1] * b[3 + j] + a[i * 3 + 2] * b[6 + j];
}

/* m = [v]x. */
static inline void hat(const double *v, double *m) {
    m[0] = 0.0;   m[1] = -v[2]; m[2] = v[1];
    m[3] = v[2];  m[4] = 0.0;   m[5] = -v[0];
    m[6] = -v[1]; m[7] = v[0];  m[8] = 0.0;
}

/* Ad(A^-1) of A = (r, t) is [[rt, sm], [0, rt]] with rt = r^T and sm = [s]x r^T, s = -r^T t: its blocks. */
static inline void adjoint_inverse_blocks(const double *r, const double *t, double *rt, double *sm) {
    double s[3], sh[9];
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < 3; k++) rt[i * 3 + k] = r[k * 3 + i];
    for (int i = 0; i < 3; i++) s[i] = -(rt[i * 3] * t[0] + rt[i * 3 + 1] * t[1] + rt[i * 3 + 2] * t[2]);
    hat(s, sh);
    mul33(sh, rt, sm);
}

/* Ad(A^-1) of A = (r, t) as a 6 x 6 matrix m. */
static inline void adjoint_inverse(const double *r, const double *t, double *m) {
    double rt[9], sm[9];
    adjoint_inverse_blocks(r, t, rt, sm);
    memset(m, 0, 36 * sizeof(double));
    for (int i = 0; i < 3; i++)
        for (int k = 0; k < 3; k++) {
            m[i * 6 + k] = m[(i + 3) * 6 + 3 + k] = rt[i * 3 + k];
            m[i * 6 + 3 + k] = sm[i * 3 + k];
        }
}

/* a = sin(theta) / theta, b = (1 - cos(theta)) / theta^2 and c = (theta - sin(theta)) / theta^3 from
 * theta^2: _soa.exp_coefficients' formulas and small-angle threshold (1e-5 in theta^2, float64). */
static inline void so3_coefficients(double theta2, double *a, double *b, double *c) {
    if (theta2 < 1e-5) {
        double t4 = theta2 * theta2;
        *a = 1.0 - theta2 / 6.0 + t4 / 120.0;
        *b = 0.5 - theta2 / 24.0 + t4 / 720.0;
        *c = 1.0 / 6.0 - theta2 / 120.0 + t4 / 5040.0;
    } else {
        double theta = sqrt(theta2), s = sin(theta), half = 0.5 * theta;
        double half_sinc = sin(half) / half;
        *a = s / theta;
        *b = half_sinc * 0.5 * half_sinc;
        *c = (theta - s) / (theta2 * theta);
    }
}

/* r (3, 3) = (1 - q theta^2) I + p [w]x + q w w^T (_soa.rotation_from_coefficients): exp([w]x) for
 * (p, q) = (a, b), the right Jacobian of SO(3) for (-b, c). */
static inline void rodrigues(const double *w, double theta2, double p, double q, double *r) {
    double x = w[0], y = w[1], z = w[2], co = 1.0 - q * theta2;
    double px = p * x, py = p * y, pz = p * z, qx = q * x, qy = q * y;
    double qxy = qx * y, qxz = qx * z, qyz = qy * z;
    r[0] = co + qx * x; r[1] = qxy - pz;      r[2] = qxz + py;
    r[3] = qxy + pz;    r[4] = co + qy * y;   r[5] = qyz - px;
    r[6] = qxz - py;    r[7] = qyz + px;      r[8] = co + q * z * z;
}

/* exp([u, w]) as rotation r (3, 3) and translation t (3): _soa.exp_se3's formulas. */
static inline void exp_se3(const double *xi, double *r, double *t) {
    const double *u = xi, *w = xi + 3;
    double theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    double a, b, c;
    so3_coefficients(theta2, &a, &b, &c);
    rodrigues(w, theta2, a, b, r);
    double wu[3] = {w[1] * u[2] - w[2] * u[1], w[2] * u[0] - w[0] * u[2], w[0] * u[1] - w[1] * u[0]};
    double wwu[3] = {w[1] * wu[2] - w[2] * wu[1], w[2] * wu[0] - w[0] * wu[2], w[0] * wu[1] - w[1] * wu[0]};
    for (int i = 0; i < 3; i++) t[i] = u[i] + b * wu[i] + c * wwu[i];
}

/* c = a b for 6 x 6 matrices. */
static inline void mul66(const double *a, const double *b, double *c) {
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) {
            double s = 0.0;
            for (int k = 0; k < 6; k++) s += a[i * 6 + k] * b[k * 6 + j];
            c[i * 6 + j] = s;
        }
}

/* The right Jacobian of SE(3) at xi = [u, w] ([upsilon, omega] order) as its blocks, J_r = [[a, b], [0, a]]
 * (3 x 3 each): I - c1 ad + c2 ad^2 - c3 ad^3 + c4 ad^4 of ad = ad_xi, summed block by block, with
 * ad^k = [[W^k, P_k], [0, W^k]] for W = [w]x, V = [u]x, P_1 = V, P_(k+1) = W P_k + V W^k. The same sums as
 * the 6 x 6 powers of ad without their zero blocks: 9 products of 3 x 3 matrices instead of 3 of 6 x 6
 * (243 against 648 multiply-adds). */
static inline void right_jacobian_se3_blocks(const double *xi, double *a, double *b) {
    const double *w = xi + 3;
    double theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    double c1, c2, c3, c4;
    double t4 = theta2 * theta2, t6 = t4 * theta2;
    if (theta2 < 1e-2) {
        c1 = 0.5 - t4 / 720.0 + t6 / 20160.0;
        c2 = 1.0 / 6.0 - t4 / 5040.0 + t6 / 181440.0;
        c3 = 1.0 / 24.0 - theta2 / 360.0 + t4 / 13440.0 - t6 / 907200.0;
        c4 = 1.0 / 120.0 - theta2 / 2520.0 + t4 / 120960.0 - t6 / 9979200.0;
    } else {
        double theta = sqrt(theta2), s = sin(theta), co = cos(theta);
        c1 = (4.0 - theta * s - 4.0 * co) / (2.0 * theta2);
        c2 = (4.0 * theta - 5.0 * s + theta * co) / (2.0 * theta2 * theta);
        c3 = (2.0 - theta * s - 2.0 * co) / (2.0 * theta2 * theta2);
        c4 = (2.0 * theta - 3.0 * s + theta * co) / (2.0 * theta2 * theta2 * theta);
    }
    double w1[9], w2[9], w3[9], w4[9], p1[9], p2[9], p3[9], p4[9], x[9], y[9];
    hat(w, w1);
    hat(xi, p1);
    mul33(w1, w1, w2);
    mul33(w2, w1, w3);
    mul33(w2, w2, w4);
    mul33(w1, p1, x); /* P_2 = W V + V W */
    mul33(p1, w1, y);
    for (int i = 0; i < 9; i++) p2[i] = x[i] + y[i];
    mul33(w1, p2, x); /* P_3 = W P_2 + V W^2 */
    mul33(p1, w2, y);
    for (int i = 0; i < 9; i++) p3[i] = x[i] + y[i];
    mul33(w1, p3, x); /* P_4 = W P_3 + V W^3 */
    mul33(p1, w3, y);
    for (int i = 0; i < 9; i++) p4[i] = x[i] + y[i];
    for (int i = 0; i < 9; i++) {
        a[i] = -c1 * w1[i] + c2 * w2[i] - c3 * w3[i] + c4 * w4[i];
        b[i] = -c1 * p1[i] + c2 * p2[i] - c3 * p3[i] + c4 * p4[i];
    }
    for (int i = 0; i < 3; i++) a[i * 4] += 1.0;
}

/* A spline's queries for the closed-form local Jacobians (_native_kernels.c): query q of Q belongs to
 * batch element q / per_batch and reads control poses segment[q] ... segment[q] + steps of rotation_k
 * (B, K, 3, 3) and position_k (B, K, 3), relative vectors and their Jacobians segment[q] ...
 * segment[q] + steps - 1 of relative_k (B, K - 1, 6), earlier_k and later_k (B, K - 1, 6, 6), and its
 * column q of basis (4, steps, Q). */
typedef struct {
    int64_t queries, per_batch, knots;
    int steps, derivatives;
    const int64_t *segment;
    const double *basis, *rotation_k, *position_k, *relative_k, *earlier_k, *later_k;
} SplineQueries;

/* Query q's rotation (3, 3), outputs (n), their Jacobians in its control poses (n, 6 (steps + 1); not
 * computed when local is NULL) and their time derivatives (n), n = 6 (1 + derivatives). */
void torchspline_spline_query(const SplineQueries *s, int64_t q, double *rotation, double *value, double *local, double *time);

/* Rows out (d rows, stride apart, columns 0 ... 6 (steps + 1) - 1) = y local for y (d x n, d at most
 * TORCHSPLINE_REVERSE_ROWS), local the Jacobians torchspline_spline_query gives, computed backwards
 * through the recurrences without them. */
#define TORCHSPLINE_REVERSE_ROWS 6
void torchspline_spline_query_rows(const SplineQueries *s, int64_t q, int d, const double *y, double *out, int stride);

#endif
