/* 3-vector and 3 x 3 helpers shared by the C sources of torchspline._native (row-major matrices). */
#ifndef TORCHSPLINE_NATIVE_COMMON_H
#define TORCHSPLINE_NATIVE_COMMON_H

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
