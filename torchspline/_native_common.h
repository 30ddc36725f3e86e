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

#endif
