/* 3-vector and 3 x 3 helpers shared by the C sources of torchspline._native (row-major matrices). */
#ifndef TORCHSPLINE_NATIVE_COMMON_H
#define TORCHSPLINE_NATIVE_COMMON_H

#include <math.h>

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

/* exp([u, w]) as rotation r (3, 3) and translation t (3): _soa.exp_se3's formulas and small-angle
 * threshold (1e-5 in theta^2, float64). */
static inline void exp_se3(const double *xi, double *r, double *t) {
    const double *u = xi, *w = xi + 3;
    double theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    double a, b, c;
    if (theta2 < 1e-5) {
        double t4 = theta2 * theta2;
        a = 1.0 - theta2 / 6.0 + t4 / 120.0;
        b = 0.5 - theta2 / 24.0 + t4 / 720.0;
        c = 1.0 / 6.0 - theta2 / 120.0 + t4 / 5040.0;
    } else {
        double theta = sqrt(theta2), s = sin(theta), half = 0.5 * theta;
        double half_sinc = sin(half) / half;
        a = s / theta;
        b = half_sinc * 0.5 * half_sinc;
        c = (theta - s) / (theta2 * theta);
    }
    double x = w[0], y = w[1], z = w[2], co = 1.0 - b * theta2;
    double ax = a * x, ay = a * y, az = a * z, bx = b * x, by = b * y;
    double bxy = bx * y, bxz = bx * z, byz = by * z;
    r[0] = co + bx * x; r[1] = bxy - az;      r[2] = bxz + ay;
    r[3] = bxy + az;    r[4] = co + by * y;   r[5] = byz - ax;
    r[6] = bxz - ay;    r[7] = byz + ax;      r[8] = co + b * z * z;
    double wu[3] = {w[1] * u[2] - w[2] * u[1], w[2] * u[0] - w[0] * u[2], w[0] * u[1] - w[1] * u[0]};
    double wwu[3] = {w[1] * wu[2] - w[2] * wu[1], w[2] * wu[0] - w[0] * wu[2], w[0] * wu[1] - w[1] * wu[0]};
    for (int i = 0; i < 3; i++) t[i] = u[i] + b * wu[i] + c * wwu[i];
}

/* A spline's queries for the closed-form local Jacobians (_native_kernels.c): query q of Q belongs to
 * batch element q / per_batch and reads control poses segment[q] ... segment[q] + steps of rotation_k
 * (B, K, 3, 3) and position_k (B, K, 3), relative vectors and their Jacobians segment[q] ...
 * segment[q] + steps - 1 of relative_k (B, K - 1, 6), earlier_k and later_k (B, K - 1, 6, 6), and its
 * column q of basis (4, steps, Q). */
typedef struct {
    long queries, per_batch, knots;
    int steps, derivatives;
    const long *segment;
    const double *basis, *rotation_k, *position_k, *relative_k, *earlier_k, *later_k;
} SplineQueries;

/* Query q's rotation (3, 3), outputs (n), their Jacobians in its control poses (n, 6 (steps + 1); not
 * computed when local is NULL) and their time derivatives (n), n = 6 (1 + derivatives). */
void torchspline_spline_query(const SplineQueries *s, long q, double *rotation, double *value, double *local, double *time);

#endif
