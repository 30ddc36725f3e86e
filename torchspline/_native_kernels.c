/* se3_local_jacobians of torchspline/_local_jacobians.py, one query per loop iteration, float64.
 *
 * The same recurrences, formulas and small-angle thresholds as the eager code (its docstring has the
 * mathematics); tests/test_native.py compares the two. Matrices are row-major; a Jacobian block has
 * 6 * N columns (N control poses), of which only the first 6 (j + 2) can be non-zero after step j.
 *
 * Per query (Q queries, S = N - 1 steps): its first control pose's rotation (3, 3) and position (3),
 * the S relative vectors (S, 6) and their Jacobians (S, 6, 6) it reads, and basis (4, S, Q): the
 * cumulative basis values and their first three time derivatives; out_rotation (Q, 3, 3), out_value
 * (Q, n), out_local (Q, n, 6 N), out_time (Q, n), n = 6 (1 + derivatives).
 */
#include <math.h>
#include <string.h>

#include "_native_common.h"

#define MAX_ORDER 8
#define MAX_W (6 * MAX_ORDER)

/* One step of the product formula, T <- T exp(lam d): the step's tangent, rotation and translation
 * are written out, the pose (rotation, position) is updated in place. */
static void advance(double lam, const double *d, double *rotation, double *position, double *step, double *step_rotation,
                    double *step_translation) {
    double moved[3], r_new[9];
    for (int i = 0; i < 6; i++) step[i] = lam * d[i];
    exp_se3(step, step_rotation, step_translation);
    mat_vec3(rotation, step_translation, moved);
    for (int i = 0; i < 3; i++) {
        position[i] += moved[i];
        for (int k = 0; k < 3; k++)
            r_new[i * 3 + k] = rotation[i * 3] * step_rotation[k] + rotation[i * 3 + 1] * step_rotation[3 + k] + rotation[i * 3 + 2] * step_rotation[6 + k];
    }
    memcpy(rotation, r_new, sizeof r_new);
}

/* The 6 x 6 matrices of the recurrences are block upper triangular, and their products below skip the
 * zero blocks: Ad(A^-1) = [[rt, sm], [0, rt]] (rt = R^T, sm = [-R^T t]x R^T: adjoint_inverse_blocks), ad_x =
 * [[w^, v^], [0, w^]] for x = [v, w] (applied as cross products) and the right Jacobian [[a, b], [0, a]]
 * (right_jacobian_se3_blocks). Against the full 6 x 6 products (and copies of the step's matrices where
 * pointers are now swapped), 8 x 2,000 cubic queries on the 2-core CI VM, both builds alternating in one
 * process (medians of 21, one thread): 1.24-1.34x faster with two derivatives, 1.24-1.27x with one (with
 * its constant-size case in one_query), 1.10-1.14x with none; the results within 4e-16 relative. */

/* out (6 x stride) = [[p, q], [0, p]] in (6 rows of stride), columns 0 ... cols - 1; columns cols ...
 * stride - 1 of out zeroed. p, q 3 x 3; in and out distinct. */
static inline __attribute__((always_inline)) void upper_cols(const double *p, const double *q, const double *in, double *out, int cols,
                                                              int stride) {
    const double *i0 = in, *i1 = in + stride, *i2 = in + 2 * stride, *i3 = in + 3 * stride, *i4 = in + 4 * stride, *i5 = in + 5 * stride;
    for (int i = 0; i < 3; i++) {
        const double *pr = p + i * 3, *qr = q + i * 3;
        double *top = out + i * stride, *bottom = out + (i + 3) * stride;
        for (int j = 0; j < cols; j++) {
            top[j] = pr[0] * i0[j] + pr[1] * i1[j] + pr[2] * i2[j] + qr[0] * i3[j] + qr[1] * i4[j] + qr[2] * i5[j];
            bottom[j] = pr[0] * i3[j] + pr[1] * i4[j] + pr[2] * i5[j];
        }
        for (int j = cols; j < stride; j++) top[j] = bottom[j] = 0.0;
    }
}

/* y (6) = [[p, q], [0, p]] x (6). */
static inline __attribute__((always_inline)) void upper_vec(const double *p, const double *q, const double *x, double *y) {
    for (int i = 0; i < 3; i++) {
        y[i] = p[i * 3] * x[0] + p[i * 3 + 1] * x[1] + p[i * 3 + 2] * x[2] + q[i * 3] * x[3] + q[i * 3 + 1] * x[4] + q[i * 3 + 2] * x[5];
        y[i + 3] = p[i * 3] * x[3] + p[i * 3 + 1] * x[4] + p[i * 3 + 2] * x[5];
    }
}

/* out (6 rows of out_stride) += scale ad_x in (6 rows of in_stride), columns 0 ... cols - 1. */
static inline __attribute__((always_inline)) void ad_cols_add(const double *x, double scale, const double *in, int in_stride, double *out,
                                                               int out_stride, int cols) {
    const double v0 = scale * x[0], v1 = scale * x[1], v2 = scale * x[2], w0 = scale * x[3], w1 = scale * x[4], w2 = scale * x[5];
    const double *t0 = in, *t1 = in + in_stride, *t2 = in + 2 * in_stride, *b0 = in + 3 * in_stride, *b1 = in + 4 * in_stride,
                 *b2 = in + 5 * in_stride;
    double *o0 = out, *o1 = out + out_stride, *o2 = out + 2 * out_stride, *o3 = out + 3 * out_stride, *o4 = out + 4 * out_stride,
           *o5 = out + 5 * out_stride;
    for (int j = 0; j < cols; j++) {
        o0[j] += w1 * t2[j] - w2 * t1[j] + v1 * b2[j] - v2 * b1[j];
        o1[j] += w2 * t0[j] - w0 * t2[j] + v2 * b0[j] - v0 * b2[j];
        o2[j] += w0 * t1[j] - w1 * t0[j] + v0 * b1[j] - v1 * b0[j];
        o3[j] += w1 * b2[j] - w2 * b1[j];
        o4[j] += w2 * b0[j] - w0 * b2[j];
        o5[j] += w0 * b1[j] - w1 * b0[j];
    }
}

/* y (6) = ad_x z (6): [w x z_v + v x z_w, w x z_w]. */
static inline __attribute__((always_inline)) void ad_vec(const double *x, const double *z, double *y) {
    double a[3], b[3], c[3];
    cross(x + 3, z, a);
    cross(x, z + 3, b);
    cross(x + 3, z + 3, c);
    for (int i = 0; i < 3; i++) {
        y[i] = a[i] + b[i];
        y[i + 3] = c[i];
    }
}

/* out (3 x W) = r (3 x 3) x in (3 x W), in and out with stride W. */
static void rot3w(const double *r, const double *in, double *out, int cols, int stride) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < cols; j++)
            out[i * stride + j] = r[i * 3] * in[j] + r[i * 3 + 1] * in[stride + j] + r[i * 3 + 2] * in[2 * stride + j];
}

/* out (3 x W) += a x (each column of in (3 x W)), times sign. */
static void add_cross_cols(const double *a, const double *in, double *out, int cols, int stride, double sign) {
    for (int j = 0; j < cols; j++) {
        double x = in[j], y = in[stride + j], z = in[2 * stride + j];
        out[j] += sign * (a[1] * z - a[2] * y);
        out[stride + j] += sign * (a[2] * x - a[0] * z);
        out[2 * stride + j] += sign * (a[0] * y - a[1] * x);
    }
}

/* xi's and dxi's values across one step (their Jacobians aside), for query_body and rows_body alike:
 * with A = Ad(exp(step)^-1) = [[rt, sm], [0, rt]], carried = A xi and xi_new = carried + dlam d; with
 * derivatives >= 1 also carried_dot = A dxi, v = ad_xi_new d and dxi_new = carried_dot + ddlam d + dlam v. */
static inline __attribute__((always_inline)) void twist_step(const double *rt, const double *sm, const double *d, double dlam, double ddlam,
                                                             int derivatives, const double *xi, const double *dxi, double *carried,
                                                             double *xi_new, double *carried_dot, double *v, double *dxi_new) {
    upper_vec(rt, sm, xi, carried);
    for (int i = 0; i < 6; i++) xi_new[i] = carried[i] + dlam * d[i];
    if (derivatives < 1) return;
    upper_vec(rt, sm, dxi, carried_dot);
    ad_vec(xi_new, d, v);
    for (int i = 0; i < 6; i++) dxi_new[i] = carried_dot[i] + ddlam * d[i] + dlam * v[i];
}

static inline __attribute__((always_inline)) void query_body(const int steps, const int derivatives, const double *rotation0,
                                                             const double *position0, const double *relative, const double *earlier,
                                                             const double *later, const double *basis, int64_t q, int64_t queries,
                                                             double *out_rotation, double *out_value, double *out_local, double *out_time) {
    const int n_poses = steps + 1, wmax = 6 * n_poses;
    double rotation[9], position[3];
    memcpy(rotation, rotation0, sizeof rotation);
    memcpy(position, position0, sizeof position);
    /* eps, d_xi and d_dxi (6 x W each) and their next values, swapped after each step */
    double buffers[6][6 * MAX_W];
    double *eps = buffers[0], *d_xi = buffers[1], *d_dxi = buffers[2], *eps_new = buffers[3], *d_xi_new = buffers[4], *d_dxi_new = buffers[5];
    double xi[6] = {0}, dxi[6] = {0}, ddxi[6] = {0};
    double rt[9], sm[9], ja[9], jb[9], dd[72], eta[72], m[36];
    int eps_cols = 6, dxi_cols = 0;
    const int jacobians = out_local != NULL; /* otherwise the outputs and their time derivatives only */
    if (jacobians) { /* epsilon = Ad(T_s^-1), the columns of increment 0 */
        adjoint_inverse(rotation, position, m);
        for (int i = 0; i < 6; i++) {
            for (int j = 0; j < 6; j++) eps[i * wmax + j] = m[i * 6 + j];
            for (int j = 6; j < wmax; j++) eps[i * wmax + j] = 0.0;
        }
    }
    for (int j = 0; j < steps; j++) {
        const int first = 6 * j, width = 6 * j + 12;
        const double *d = relative + j * 6;
        const double lam = basis[(0 * steps + j) * queries + q], dlam = basis[(1 * steps + j) * queries + q];
        const double ddlam = basis[(2 * steps + j) * queries + q], dddlam = basis[(3 * steps + j) * queries + q];
        double step[6], step_rotation[9], step_translation[3];
        advance(lam, d, rotation, position, step, step_rotation, step_translation);
        adjoint_inverse_blocks(step_rotation, step_translation, rt, sm); /* Ad(exp(step)^-1) */
        if (jacobians) {
            for (int i = 0; i < 6; i++)
                for (int k = 0; k < 6; k++) {
                    dd[i * 12 + k] = earlier[j * 36 + i * 6 + k];
                    dd[i * 12 + 6 + k] = later[j * 36 + i * 6 + k];
                }
            right_jacobian_se3_blocks(step, ja, jb);
            upper_cols(ja, jb, dd, eta, 12, 12);
            for (int i = 0; i < 72; i++) eta[i] *= lam;
            upper_cols(rt, sm, eps, eps_new, eps_cols, wmax);
            for (int i = 0; i < 6; i++)
                for (int k = 0; k < 12; k++) eps_new[i * wmax + first + k] += eta[i * 12 + k];
            double *swap = eps;
            eps = eps_new, eps_new = swap;
            eps_cols = width;
        }
        double carried[6], xi_new[6], carried_dot[6], v[6], dxi_new[6];
        twist_step(rt, sm, d, dlam, ddlam, derivatives, xi, dxi, carried, xi_new, carried_dot, v, dxi_new);
        if (derivatives >= 1) {
            if (jacobians) {
                upper_cols(rt, sm, d_xi, d_xi_new, dxi_cols, wmax);
                for (int i = 0; i < 6; i++)
                    for (int k = 0; k < 12; k++) d_xi_new[i * wmax + first + k] += dlam * dd[i * 12 + k];
                ad_cols_add(carried, 1.0, eta, 12, d_xi_new + first, wmax, 12);
            }
            if (derivatives >= 2) {
                double w1[6], w2[6], w3[6];
                if (jacobians) {
                    upper_cols(rt, sm, d_dxi, d_dxi_new, dxi_cols, wmax);
                    for (int i = 0; i < 6; i++)
                        for (int k = 0; k < 12; k++) d_dxi_new[i * wmax + first + k] += ddlam * dd[i * 12 + k];
                    ad_cols_add(carried_dot, 1.0, eta, 12, d_dxi_new + first, wmax, 12);
                    ad_cols_add(xi_new, dlam, dd, 12, d_dxi_new + first, wmax, 12);
                    ad_cols_add(d, -dlam, d_xi_new, wmax, d_dxi_new, wmax, width);
                    double *swap = d_dxi;
                    d_dxi = d_dxi_new, d_dxi_new = swap;
                }
                upper_vec(rt, sm, ddxi, w1);
                ad_vec(d, carried_dot, w2);
                ad_vec(dxi_new, d, w3);
                for (int i = 0; i < 6; i++) ddxi[i] = w1[i] - dlam * w2[i] + dddlam * d[i] + ddlam * v[i] + dlam * w3[i];
            }
            if (jacobians) {
                double *swap = d_xi;
                d_xi = d_xi_new, d_xi_new = swap;
            }
            memcpy(dxi, dxi_new, sizeof dxi);
            dxi_cols = width;
        }
        memcpy(xi, xi_new, sizeof xi);
    }

    const double *v_body = xi, *omega = xi + 3;
    const double *e_local = eps + 3 * wmax, *p_local = eps;
    double *value = out_value, *dl = out_local, *dt = out_time;
    memcpy(out_rotation, rotation, sizeof rotation);
    double rv[3];
    mat_vec3(rotation, v_body, rv);
    for (int i = 0; i < 3; i++) {
        value[i] = 0.0;
        value[3 + i] = position[i];
        dt[i] = omega[i];
        dt[3 + i] = rv[i];
    }
    if (jacobians) {
        memcpy(dl, e_local, sizeof(double) * 3 * wmax);
        rot3w(rotation, p_local, dl + 3 * wmax, wmax, wmax);
    }
    if (derivatives >= 1) {
        const double *dv_body = dxi, *domega = dxi + 3;
        double u[3], ru[3], block[3 * MAX_W];
        cross(omega, v_body, u);
        for (int i = 0; i < 3; i++) u[i] += dv_body[i];
        mat_vec3(rotation, u, ru);
        for (int i = 0; i < 3; i++) {
            value[6 + i] = omega[i];
            value[9 + i] = rv[i];
            dt[6 + i] = domega[i];
            dt[9 + i] = ru[i];
        }
        if (jacobians) {
            memcpy(dl + 6 * wmax, d_xi + 3 * wmax, sizeof(double) * 3 * wmax);
            memcpy(block, d_xi, sizeof(double) * 3 * wmax);
            add_cross_cols(v_body, e_local, block, wmax, wmax, -1.0);
            rot3w(rotation, block, dl + 9 * wmax, wmax, wmax);
        }
        if (derivatives >= 2) {
            const double *ddv_body = ddxi, *ddomega = ddxi + 3;
            double u_dot[3], c1[3], c2[3], ou[3], rou[3];
            cross(domega, v_body, c1);
            cross(omega, dv_body, c2);
            for (int i = 0; i < 3; i++) u_dot[i] = c1[i] + c2[i] + ddv_body[i];
            cross(omega, u, ou);
            for (int i = 0; i < 3; i++) ou[i] += u_dot[i];
            mat_vec3(rotation, ou, rou);
            for (int i = 0; i < 3; i++) {
                value[12 + i] = domega[i];
                value[15 + i] = ru[i];
                dt[12 + i] = ddomega[i];
                dt[15 + i] = rou[i];
            }
            if (jacobians) {
                memcpy(dl + 12 * wmax, d_dxi + 3 * wmax, sizeof(double) * 3 * wmax);
                memcpy(block, d_dxi, sizeof(double) * 3 * wmax);
                add_cross_cols(u, e_local, block, wmax, wmax, -1.0);
                add_cross_cols(v_body, d_xi + 3 * wmax, block, wmax, wmax, -1.0);
                add_cross_cols(omega, d_xi, block, wmax, wmax, 1.0);
                rot3w(rotation, block, dl + 15 * wmax, wmax, wmax);
            }
        }
    }
}

/* query_body with the cubic spline's sizes as constants (4 control poses, 24 columns), so that the
 * compiler unrolls and vectorises its loops: 2.1-2.2 against 2.7 us per query with two derivatives
 * on the 2-core CI VM (a standalone harness, alternating), the results the same to the bit. One
 * derivative likewise (added with the block products, whose comment has its figure). */
static void one_query(int steps, int derivatives, const double *rotation0, const double *position0, const double *relative,
                      const double *earlier, const double *later, const double *basis, int64_t q, int64_t queries,
                      double *out_rotation, double *out_value, double *out_local, double *out_time) {
    if (steps == 3 && derivatives == 2)
        query_body(3, 2, rotation0, position0, relative, earlier, later, basis, q, queries, out_rotation, out_value, out_local, out_time);
    else if (steps == 3 && derivatives == 1)
        query_body(3, 1, rotation0, position0, relative, earlier, later, basis, q, queries, out_rotation, out_value, out_local, out_time);
    else if (steps == 3 && derivatives == 0)
        query_body(3, 0, rotation0, position0, relative, earlier, later, basis, q, queries, out_rotation, out_value, out_local, out_time);
    else
        query_body(steps, derivatives, rotation0, position0, relative, earlier, later, basis, q, queries, out_rotation, out_value, out_local,
                   out_time);
}

void torchspline_spline_query(const SplineQueries *s, int64_t q, double *rotation, double *value, double *local, double *time) {
    const int64_t b = q / s->per_batch, first = s->segment[q], pose = b * s->knots + first, pair = b * (s->knots - 1) + first;
    one_query(s->steps, s->derivatives, s->rotation_k + pose * 9, s->position_k + pose * 3, s->relative_k + pair * 6,
              s->earlier_k + pair * 36, s->later_k + pair * 36, s->basis, q, s->queries, rotation, value, local, time);
}

/* Row-vector products for the reverse accumulation below, four rows at a time: component i of the
 * rows in y[i] (a v4 of _native_common.h). out (6) = y [[p, q], [0, p]] = [y_t p, y_t q + y_b p]
 * (y_t, y_b the first and last three components); y and out distinct. */

static inline __attribute__((always_inline)) void vrow_upper(const double *p, const double *q, const v4 *y, v4 *out) {
    for (int k = 0; k < 3; k++) {
        out[k] = y[0] * p[k] + y[1] * p[3 + k] + y[2] * p[6 + k];
        out[3 + k] = y[0] * q[k] + y[1] * q[3 + k] + y[2] * q[6 + k] + y[3] * p[k] + y[4] * p[3 + k] + y[5] * p[6 + k];
    }
}

/* out (6) += scale y ad_x = scale [y_t x w, y_t x v + y_b x w] for x = [v, w] (y [a]x = y x a). */
static inline __attribute__((always_inline)) void vrow_ad_add(const double *x, double scale, const v4 *y, v4 *out) {
    const double v0 = scale * x[0], v1 = scale * x[1], v2 = scale * x[2], w0 = scale * x[3], w1 = scale * x[4], w2 = scale * x[5];
    out[0] += y[1] * w2 - y[2] * w1;
    out[1] += y[2] * w0 - y[0] * w2;
    out[2] += y[0] * w1 - y[1] * w0;
    out[3] += y[1] * v2 - y[2] * v1 + y[4] * w2 - y[5] * w1;
    out[4] += y[2] * v0 - y[0] * v2 + y[5] * w0 - y[3] * w2;
    out[5] += y[0] * v1 - y[1] * v0 + y[3] * w1 - y[4] * w0;
}

static inline int vnonzero6(const v4 *y) {
    for (int i = 0; i < 6; i++)
        for (int a = 0; a < 4; a++)
            if (y[i][a] != 0.0) return 1;
    return 0;
}

/* The rows y local (d x 6 N) of query_body's Jacobians local (n x 6 N) for y (d x n), without forming
 * local: the same recurrences run backwards for the d rows (reverse accumulation) instead of forwards for
 * the 6 N columns.
 *
 * Forward, with A = Ad(exp(step)^-1), eta = lam J_r(step) dd and E(.) the step's 12 columns, the
 * Jacobians of the pose (eps), of xi (D1) and of its time derivative (D2) go
 *   eps' = A eps + E(eta),   D1' = A D1 + E(dlam dd + ad_c eta),
 *   D2' = A D2 - dlam ad_d D1' + E(ddlam dd + ad_c' eta + dlam ad_xi' dd)
 * (c = A xi, c' = A dxi, xi' the new xi). Backwards, the rows' adjoints (ye, y1, y2) of (eps', D1', D2')
 * give with y1' = y1 - dlam y2 ad_d the step's columns (lam (ye + y1' ad_c + y2 ad_c') J_r + dlam y1' +
 * ddlam y2 + dlam y2 ad_xi') dd, and become (ye A, y1' A, y2 A). The rows go four at a time, each
 * adjoint's components as 4-wide vectors; an adjoint exactly zero in all four (the pose rows' y1 and y2)
 * is skipped: the same sums without their zero terms.
 *
 * Against the forward product, in the Gauss-Newton sums of 8 x 2,000 rows of their own queries on the
 * 2-core CI VM (both builds with fused multiply-adds, alternating in one process, medians of 15; one
 * thread / two): IMU rows (d = 6, two derivatives) 1.41x / 1.62x faster, pose rows (d = 6, none)
 * 1.29x / 1.20x, corners (d = 2) 1.42x / 1.29x, with one derivative 1.45x / 1.41x; the sums within
 * 1e-15 relative. One row at a time in scalar code the IMU rows were 1.23-1.27x slower than this (the
 * same run); rows side by side left to the auto-vectoriser (a 6 x 8 layout) slower still. */
static inline __attribute__((always_inline)) void rows_body(const int steps, const int derivatives, const double *rotation0,
                                                            const double *position0, const double *relative, const double *earlier,
                                                            const double *later, const double *basis, int64_t q, int64_t queries, int d,
                                                            const double *y, double *out, int stride) {
    const int n = 6 * (1 + derivatives), w = 6 * (steps + 1);
    double rotation[9], position[3], xi[6] = {0}, dxi[6] = {0};
    double lam[MAX_ORDER], dlam[MAX_ORDER], ddlam[MAX_ORDER];
    double rt[MAX_ORDER][9], sm[MAX_ORDER][9], ja[MAX_ORDER][9], jb[MAX_ORDER][9], c[MAX_ORDER][6], cd[MAX_ORDER][6], xn[MAX_ORDER][6];
    memcpy(rotation, rotation0, sizeof rotation);
    memcpy(position, position0, sizeof position);
    for (int j = 0; j < steps; j++) { /* the values, as query_body's (twist_step) */
        const double *dj = relative + j * 6;
        lam[j] = basis[(0 * steps + j) * queries + q], dlam[j] = basis[(1 * steps + j) * queries + q];
        ddlam[j] = basis[(2 * steps + j) * queries + q];
        double step[6], step_rotation[9], step_translation[3];
        advance(lam[j], dj, rotation, position, step, step_rotation, step_translation);
        adjoint_inverse_blocks(step_rotation, step_translation, rt[j], sm[j]);
        right_jacobian_se3_blocks(step, ja[j], jb[j]);
        double v[6], dxi_new[6];
        twist_step(rt[j], sm[j], dj, dlam[j], ddlam[j], derivatives, xi, dxi, c[j], xn[j], cd[j], v, dxi_new);
        if (derivatives >= 1) memcpy(dxi, dxi_new, sizeof dxi);
        memcpy(xi, xn[j], sizeof xi);
    }
    const double *v_body = xi, *omega = xi + 3;
    double u[3], rt0[9], sm0[9];
    cross(omega, v_body, u);
    for (int i = 0; i < 3; i++) u[i] += dxi[i];
    adjoint_inverse_blocks(rotation0, position0, rt0, sm0);
    for (int a0 = 0; a0 < d; a0 += 4) { /* rows a0 ... a0 + 3 side by side, rows past d zero */
        v4 ye[6] = {0}, y1[6] = {0}, y2[6] = {0};
        for (int a = a0; a < d && a < a0 + 4; a++) {
            const double *ya = y + a * n;
            double e[6], o[6] = {0}, t[6] = {0}, z[3];
            /* the outputs' adjoints: rotation eps_b, position R eps_t, angular velocity D1_b, velocity R
             * (D1_t - v x eps_b), angular acceleration D2_b, acceleration R (D2_t - u x eps_b - v x D1_b
             * + w x D1_t) */
            mat_t_vec3(rotation, ya + 3, e);
            for (int i = 0; i < 3; i++) e[3 + i] = ya[i];
            if (derivatives >= 1) {
                double vz[3];
                mat_t_vec3(rotation, ya + 9, z);
                cross(v_body, z, vz);
                for (int i = 0; i < 3; i++) o[i] = z[i], o[3 + i] = ya[6 + i], e[3 + i] += vz[i];
            }
            if (derivatives >= 2) {
                double uz[3], vz[3], zw[3];
                mat_t_vec3(rotation, ya + 15, z);
                cross(u, z, uz);
                cross(v_body, z, vz);
                cross(z, omega, zw);
                for (int i = 0; i < 3; i++) {
                    t[i] = z[i], t[3 + i] = ya[12 + i];
                    e[3 + i] += uz[i], o[3 + i] += vz[i], o[i] += zw[i];
                }
            }
            for (int i = 0; i < 6; i++) ye[i][a - a0] = e[i], y1[i][a - a0] = o[i], y2[i][a - a0] = t[i];
        }
        const int on_e = vnonzero6(ye), on_2 = derivatives >= 2 && vnonzero6(y2), on_1 = derivatives >= 1 && (on_2 || vnonzero6(y1));
        v4 columns[MAX_W];
        for (int k = 0; k < w; k++) columns[k] = (v4){0};
        for (int j = steps - 1; j >= 0; j--) {
            const double *dj = relative + j * 6;
            v4 y1p[6], h[6], g[6], next[6];
            memcpy(y1p, y1, sizeof y1p);
            if (on_2) vrow_ad_add(dj, -dlam[j], y2, y1p);
            memcpy(h, ye, sizeof h);
            if (on_1) vrow_ad_add(c[j], 1.0, y1p, h);
            if (on_2) vrow_ad_add(cd[j], 1.0, y2, h);
            vrow_upper(ja[j], jb[j], h, g);
            for (int i = 0; i < 6; i++) g[i] *= lam[j];
            if (on_1)
                for (int i = 0; i < 6; i++) g[i] += dlam[j] * y1p[i];
            if (on_2) {
                for (int i = 0; i < 6; i++) g[i] += ddlam[j] * y2[i];
                vrow_ad_add(xn[j], dlam[j], y2, g);
            }
            const double *e = earlier + j * 36, *l = later + j * 36;
            for (int k = 0; k < 6; k++) {
                v4 se = g[0] * e[k], sl = g[0] * l[k];
                for (int i = 1; i < 6; i++) se += g[i] * e[i * 6 + k], sl += g[i] * l[i * 6 + k];
                columns[6 * j + k] += se;
                columns[6 * j + 6 + k] += sl;
            }
            if (on_e) vrow_upper(rt[j], sm[j], ye, next), memcpy(ye, next, sizeof next);
            if (on_1) vrow_upper(rt[j], sm[j], y1p, y1);
            if (on_2) vrow_upper(rt[j], sm[j], y2, next), memcpy(y2, next, sizeof next);
        }
        if (on_e) {
            v4 first[6];
            vrow_upper(rt0, sm0, ye, first);
            for (int i = 0; i < 6; i++) columns[i] += first[i];
        }
        for (int a = a0; a < d && a < a0 + 4; a++)
            for (int k = 0; k < w; k++) out[a * stride + k] = columns[k][a - a0];
    }
}

/* rows_body with the cubic spline's sizes as constants, like one_query. */
static void rows_query(int steps, int derivatives, const double *rotation0, const double *position0, const double *relative,
                       const double *earlier, const double *later, const double *basis, int64_t q, int64_t queries, int d, const double *y,
                       double *out, int stride) {
    if (steps == 3 && derivatives == 2)
        rows_body(3, 2, rotation0, position0, relative, earlier, later, basis, q, queries, d, y, out, stride);
    else if (steps == 3 && derivatives == 0)
        rows_body(3, 0, rotation0, position0, relative, earlier, later, basis, q, queries, d, y, out, stride);
    else
        rows_body(steps, derivatives, rotation0, position0, relative, earlier, later, basis, q, queries, d, y, out, stride);
}

void torchspline_spline_query_rows(const SplineQueries *s, int64_t q, int d, const double *y, double *out, int stride) {
    const int64_t b = q / s->per_batch, first = s->segment[q], pose = b * s->knots + first, pair = b * (s->knots - 1) + first;
    rows_query(s->steps, s->derivatives, s->rotation_k + pose * 9, s->position_k + pose * 3, s->relative_k + pair * 6, s->earlier_k + pair * 36,
               s->later_k + pair * 36, s->basis, q, s->queries, d, y, out, stride);
}

/* The queries of SplineQueries (segment (Q,), basis (4, S, Q), the control data); out_local may be
 * NULL: the rotations, outputs and time derivatives only (torchspline_normal_equations computes the
 * Jacobians row by row from the same inputs). */
int torchspline_se3_local_jacobians(int64_t queries, int64_t per_batch, int64_t knots, int steps, int derivatives, int threads,
                                    const int64_t *segment, const double *basis, const double *rotation_k, const double *position_k,
                                    const double *relative_k, const double *earlier_k, const double *later_k,
                                    double *out_rotation, double *out_value, double *out_local, double *out_time) {
    if (steps + 1 > MAX_ORDER || steps < 1 || derivatives < 0 || derivatives > 2 || per_batch < 1) return 1;
    const int n = 6 * (1 + derivatives), wmax = 6 * (steps + 1);
    const SplineQueries s = {queries, per_batch, knots, steps, derivatives, segment, basis, rotation_k, position_k, relative_k, earlier_k, later_k};
#pragma omp parallel for schedule(static) num_threads(threads > 0 ? threads : 1)
    for (int64_t q = 0; q < queries; q++)
        torchspline_spline_query(&s, q, out_rotation + q * 9, out_value + q * n, out_local == NULL ? NULL : out_local + q * n * wmax,
                                 out_time + q * n);
    return 0;
}

/* _kernels.evaluate_lie for kind "se3" (_kernels._se3), one query per loop iteration, float64.
 *
 * Queries q = 0 .. Q - 1 belong to batch element q / per_batch; segment (Q,) and basis (3, S, Q) come
 * from _kernels._components. Control data: rotation_k (B, K, 3, 3), position_k (B, K, 3), relative_k
 * (B, K - 1, 6). Outputs: pose (Q, 4, 4); with derivatives >= 1 angular velocity (body) and velocity
 * (world), with 2 also angular acceleration (body) and acceleration (world), each (Q, 3).
 */
/* Ad(A^-1) [v; w] = [R^T (v - t x w); R^T w] for A = (R, t). */
static void adjoint_inverse_apply(const double *r, const double *t, double *v, double *w) {
    double c[3], a[3];
    cross(t, w, c);
    for (int i = 0; i < 3; i++) a[i] = v[i] - c[i];
    mat_t_vec3(r, a, v);
    double w_old[3] = {w[0], w[1], w[2]};
    mat_t_vec3(r, w_old, w);
}

int torchspline_se3_evaluate(int64_t queries, int64_t per_batch, int64_t knots, int steps, int derivatives, int threads, const int64_t *segment,
                             const double *basis, const double *rotation_k, const double *position_k, const double *relative_k,
                             double *out_pose, double *out_angular_velocity, double *out_angular_acceleration,
                             double *out_velocity, double *out_acceleration) {
    if (steps < 1 || derivatives < 0 || derivatives > 2 || per_batch < 1) return 1;
#pragma omp parallel for schedule(static) num_threads(threads > 0 ? threads : 1)
    for (int64_t q = 0; q < queries; q++) {
        const int64_t b = q / per_batch, s = segment[q];
        const double *r0 = rotation_k + (b * knots + s) * 9, *p0 = position_k + (b * knots + s) * 3;
        double rotation[9], position[3], v[3] = {0}, w[3] = {0}, dv[3] = {0}, dw[3] = {0};
        memcpy(rotation, r0, sizeof rotation);
        memcpy(position, p0, sizeof position);
        for (int j = 0; j < steps; j++) {
            const double *d = relative_k + (b * (knots - 1) + s + j) * 6, *d_v = d, *d_w = d + 3;
            const double lam = basis[(0 * steps + j) * queries + q];
            double step[6], step_rotation[9], step_translation[3];
            advance(lam, d, rotation, position, step, step_rotation, step_translation);
            if (derivatives < 1) continue;
            const double dlam = basis[(1 * steps + j) * queries + q];
            if (j > 0) adjoint_inverse_apply(step_rotation, step_translation, v, w);
            for (int i = 0; i < 3; i++) {
                v[i] += dlam * d_v[i];
                w[i] += dlam * d_w[i];
            }
            if (derivatives < 2) continue;
            const double ddlam = basis[(2 * steps + j) * queries + q];
            double c1[3], c2[3], c3[3];
            cross(w, d_v, c1);
            cross(v, d_w, c2);
            cross(w, d_w, c3);
            if (j > 0) adjoint_inverse_apply(step_rotation, step_translation, dv, dw);
            for (int i = 0; i < 3; i++) {
                dv[i] += ddlam * d_v[i] + dlam * (c1[i] + c2[i]);
                dw[i] += ddlam * d_w[i] + dlam * c3[i];
            }
        }
        double *pose = out_pose + q * 16;
        for (int i = 0; i < 3; i++) {
            for (int k = 0; k < 3; k++) pose[i * 4 + k] = rotation[i * 3 + k];
            pose[i * 4 + 3] = position[i];
            pose[12 + i] = 0.0;
        }
        pose[15] = 1.0;
        if (derivatives >= 1) {
            memcpy(out_angular_velocity + q * 3, w, sizeof w);
            mat_vec3(rotation, v, out_velocity + q * 3);
        }
        if (derivatives >= 2) {
            double a[3];
            cross(w, v, a);
            for (int i = 0; i < 3; i++) a[i] += dv[i];
            memcpy(out_angular_acceleration + q * 3, dw, sizeof dw);
            mat_vec3(rotation, a, out_acceleration + q * 3);
        }
    }
    return 0;
}

