/* The truth-free initialisation's preintegration loops (torchspline/_preintegration.py), float64: the
 * four-point Lagrange lookup (_Lookup), the prefix products of the rotation steps (_prefix_products),
 * the cubic Hermite at query times (_hermite), and the SO(3) exponential with its right Jacobian
 * (lie.exp_and_right_jacobian_so3). In torch each is a handful of small operations on a window's few
 * hundred samples and few thousand rays, which the closed form repeats at every Gauss-Newton step;
 * tests/test_preintegration.py compares the two. The lookup and the Hermite return 1 for an index out
 * of range (nothing is read there), every function 0 otherwise.
 */
#include <stddef.h>

#include "_native_common.h"

/* out (Q, C) = sum_j weights[q, j] values[stencil[q, j]] over the four samples j, values (N, C). */
int torchspline_lagrange4(int64_t queries, int64_t columns, int64_t samples, const int64_t *stencil, const double *weights, const double *values,
                          double *out) {
    for (int64_t i = 0; i < 4 * queries; i++)
        if (stencil[i] < 0 || stencil[i] >= samples) return 1;
    for (int64_t q = 0; q < queries; q++) {
        const int64_t *s = stencil + 4 * q;
        const double *w = weights + 4 * q;
        const double *v0 = values + s[0] * columns, *v1 = values + s[1] * columns, *v2 = values + s[2] * columns, *v3 = values + s[3] * columns;
        double *o = out + q * columns;
        for (int64_t c = 0; c < columns; c++) o[c] = ((w[0] * v0[c] + w[1] * v1[c]) + w[2] * v2[c]) + w[3] * v3[c];
    }
    return 0;
}

/* out[k] = in[0] in[1] ... in[k] for row-major 3 x 3 matrices in (N, 3, 3). */
int torchspline_prefix_products3(int64_t count, const double *in, double *out) {
    if (count <= 0) return 0;
    for (int i = 0; i < 9; i++) out[i] = in[i];
    for (int64_t k = 1; k < count; k++) mul33(out + 9 * (k - 1), in + 9 * k, out + 9 * k);
    return 0;
}

/* out (Q, C) = h00 p[i] + h10 h v[i] + h01 p[i + 1] + h11 h v[i + 1] with i = interval[q], the basis
 * (4, Q) and the interval lengths h (Q), position and velocity (N, C). */
int torchspline_hermite(int64_t queries, int64_t columns, int64_t samples, const int64_t *interval, const double *basis, const double *h,
                        const double *position, const double *velocity, double *out) {
    for (int64_t q = 0; q < queries; q++)
        if (interval[q] < 0 || interval[q] + 1 >= samples) return 1;
    for (int64_t q = 0; q < queries; q++) {
        const int64_t i = interval[q];
        const double h00 = basis[q], h10 = basis[queries + q] * h[q], h01 = basis[2 * queries + q], h11 = basis[3 * queries + q] * h[q];
        const double *p0 = position + i * columns, *p1 = p0 + columns, *v0 = velocity + i * columns, *v1 = v0 + columns;
        double *o = out + q * columns;
        for (int64_t c = 0; c < columns; c++) o[c] = ((h00 * p0[c] + h10 * v0[c]) + h01 * p1[c]) + h11 * v1[c];
    }
    return 0;
}

/* exp([w]x) (N, 3, 3) of rotation vectors w (N, 3) and, with jacobian not NULL, the right Jacobian
 * J_r(w) (N, 3, 3), from one set of coefficients. */
int torchspline_so3_exp(int64_t count, const double *omega, double *rotation, double *jacobian) {
    for (int64_t k = 0; k < count; k++) {
        const double *w = omega + 3 * k;
        const double theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
        double a, b, c;
        so3_coefficients(theta2, &a, &b, &c);
        rodrigues(w, theta2, a, b, rotation + 9 * k);
        if (jacobian != NULL) rodrigues(w, theta2, -b, c, jacobian + 9 * k);
    }
    return 0;
}
