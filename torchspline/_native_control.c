/* A spline's control poses and relative vectors, one knot per loop iteration, float64: what
 * SE3Spline._control_parts (lie.left_perturb_parts: exp(tangent) T_reference) and relative_tangents
 * (pair_tangents: log(T_a^-1 T_b) of neighbours, by _soa.log_so3 and _soa.log_se3) compute in torch,
 * with the same formulas, branches and thresholds; tests/test_native.py compares the two. And the
 * mocap pose term's residuals and Jacobians, which share the rotation logarithm (tests/test_mocap.py).
 */
#include <float.h>
#include <math.h>
#include <stddef.h>

#include "_native_common.h"

/* Rotation vector of a rotation matrix m (3, 3), angle in [0, pi]: _soa.log_so3. */
static void log_so3(const double *m, double *w) {
    const double v[3] = {(m[7] - m[5]) * 0.5, (m[2] - m[6]) * 0.5, (m[3] - m[1]) * 0.5};
    const double co = ((m[0] + m[4] + m[8]) + -1.0) * 0.5;
    const double s2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    const double si = sqrt(s2 > DBL_MIN ? s2 : DBL_MIN), theta = atan2(si, co);
    if (co < -0.5) { /* near pi: a a^T = (sym(R) - cos I) / (1 - cos), the column of the largest diagonal entry */
        const double inv = 1.0 / (1.0 - co);
        const double b00 = (m[0] - co) * inv, b11 = (m[4] - co) * inv, b22 = (m[8] - co) * inv;
        const double b01 = (m[1] + m[3]) * 0.5 * inv, b02 = (m[2] + m[6]) * 0.5 * inv, b12 = (m[5] + m[7]) * 0.5 * inv;
        const int use0 = b00 >= b11 && b00 >= b22, use1 = !use0 && b11 >= b22;
        const double c0 = use0 ? b00 : (use1 ? b01 : b02), c1 = use0 ? b01 : (use1 ? b11 : b12), c2 = use0 ? b02 : (use1 ? b12 : b22);
        const double chosen = use0 ? b00 : (use1 ? b11 : b22), pivot = sqrt(chosen > DBL_MIN ? chosen : DBL_MIN);
        const double axis[3] = {c0 / pivot, c1 / pivot, c2 / pivot};
        const double sign = (axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2]) < 0 ? -theta : theta;
        for (int i = 0; i < 3; i++) w[i] = sign * axis[i];
        return;
    }
    const int small = s2 < 1e-5 && co > 0;
    const double ratio = small ? (s2 / 6.0 + 1.0) + (s2 * 0.075) * s2 : theta / si;
    for (int i = 0; i < 3; i++) w[i] = ratio * v[i];
}

/* [upsilon, w] (6) of the rigid transform (m, t): _soa.log_se3. */
static void log_se3(const double *m, const double *t, double *xi) {
    double *w = xi + 3, wt[3], wwt[3];
    log_so3(m, w);
    const double theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    double e;
    if (theta2 < 1e-5) {
        e = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0;
    } else {
        const double half = 0.5 * sqrt(theta2);
        e = (1.0 - half * cos(half) / sin(half)) / theta2;
    }
    cross(w, t, wt);
    cross(w, wt, wwt);
    for (int i = 0; i < 3; i++) xi[i] = (-0.5 * wt[i] + t[i]) + e * wwt[i];
}

/* log(T_a^-1 T_b) (6) of consecutive control poses a and b = a + 1 (rotations and positions from ra,
 * pa on): R = R_a^T R_b, t = R_a^T (p_b - p_a) (pair_tangents). */
static void log_relative(const double *ra, const double *pa, double *xi) {
    const double *rb = ra + 9, *pb = pa + 3;
    double m[9], d[3], t[3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) m[i * 3 + j] = ra[i] * rb[j] + ra[3 + i] * rb[3 + j] + ra[6 + i] * rb[6 + j];
    for (int i = 0; i < 3; i++) d[i] = pb[i] - pa[i];
    mat_t_vec3(ra, d, t);
    log_se3(m, t, xi);
}

/* SO(3)'s inverse right Jacobian (3, 3) of o (3): lie.right_jacobian_inverse_so3, I + [o]x / 2 +
 * c [o]x^2 with its series for c below theta^2 = 1e-2. */
static void right_jacobian_inverse_so3(const double *o, double *out) {
    const double theta2 = o[0] * o[0] + o[1] * o[1] + o[2] * o[2];
    double c;
    if (theta2 < 1e-2) {
        c = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0 + theta2 * theta2 * theta2 / 1209600.0;
    } else {
        const double theta = sqrt(theta2), half = 0.5 * theta;
        c = 1.0 / theta2 - cos(half) / (2.0 * theta * sin(half));
    }
    double h[9], hh[9];
    hat(o, h);
    mul33(h, h, hh);
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) out[i * 3 + j] = ((i == j ? 1.0 : 0.0) + 0.5 * h[i * 3 + j]) + c * hh[i * 3 + j];
}

/* Control poses: rotation (P, 3, 3) and position (P, 3) of exp(tangent (P, 6)) reference (P, 4, 4). */
int torchspline_se3_control(int64_t poses, int threads, const double *tangent, const double *reference, double *rotation, double *position) {
    if (poses < 0) return 1;
#pragma omp parallel for schedule(static) num_threads(threads > 0 ? threads : 1)
    for (int64_t p = 0; p < poses; p++) {
        const double *ref = reference + p * 16;
        double r[9], t[3];
        exp_se3(tangent + p * 6, r, t);
        double *out_r = rotation + p * 9, *out_p = position + p * 3;
        for (int i = 0; i < 3; i++) {
            for (int j = 0; j < 3; j++) out_r[i * 3 + j] = r[i * 3] * ref[j] + r[i * 3 + 1] * ref[4 + j] + r[i * 3 + 2] * ref[8 + j];
            out_p[i] = (r[i * 3] * ref[3] + r[i * 3 + 1] * ref[7] + r[i * 3 + 2] * ref[11]) + t[i];
        }
    }
    return 0;
}

/* Relative vectors (B, K - 1, 6) log(T_k^-1 T_k+1) of control poses rotation (B, K, 3, 3) and
 * position (B, K, 3): R = R_a^T R_b, t = R_a^T (p_b - p_a). */
int torchspline_se3_relative(int64_t batch, int64_t knots, int threads, const double *rotation, const double *position, double *relative) {
    if (batch < 0 || knots < 1) return 1;
    const int64_t pairs = batch * (knots - 1);
#pragma omp parallel for schedule(static) num_threads(threads > 0 ? threads : 1)
    for (int64_t q = 0; q < pairs; q++) {
        const int64_t a = q / (knots - 1) * knots + q % (knots - 1);
        log_relative(rotation + a * 9, position + a * 3, relative + q * 6);
    }
    return 0;
}

/* The relative linearisation (SE3Spline._relative_jacobians): the relative vectors as
 * torchspline_se3_relative, and the Jacobian (B, K - 1, 6, 6) of each with respect to a left increment
 * of its later pose, J_r^-1(relative) Ad(T_b^-1) (pair_jacobian_later; the earlier pose's is its
 * negative). J_r^-1 of SE(3) as lie.right_jacobian_inverse_se3: [[J^-1, -J^-1 Q J^-1], [0, J^-1]]
 * with Q the upper-right block of the right Jacobian. */
int torchspline_se3_relative_linearisation(int64_t batch, int64_t knots, int threads, const double *rotation, const double *position,
                                           double *relative, double *later) {
    if (batch < 0 || knots < 1) return 1;
    const int64_t pairs = batch * (knots - 1);
#pragma omp parallel for schedule(static) num_threads(threads > 0 ? threads : 1)
    for (int64_t q = 0; q < pairs; q++) {
        const int64_t a = q / (knots - 1) * knots + q % (knots - 1);
        const double *rb = rotation + (a + 1) * 9, *pb = position + (a + 1) * 3;
        double m[9];
        double *xi = relative + q * 6;
        log_relative(rotation + a * 9, position + a * 3, xi);
        double inverse[9], diagonal[9], upper[9], left[9], coupling[9];
        right_jacobian_inverse_so3(xi + 3, inverse);
        right_jacobian_se3_blocks(xi, diagonal, upper); /* its upper-right block */
        for (int i = 0; i < 9; i++) left[i] = -inverse[i];
        mul33(left, upper, m);
        mul33(m, inverse, coupling);
        double j66[36] = {0}, ad66[36];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                j66[i * 6 + j] = inverse[i * 3 + j];
                j66[i * 6 + 3 + j] = coupling[i * 3 + j];
                j66[(3 + i) * 6 + 3 + j] = inverse[i * 3 + j];
            }
        adjoint_inverse(rb, pb, ad66); /* Ad(T_b^-1) */
        mul66(j66, ad66, later + q * 36);
    }
    return 0;
}

/* The mocap pose term (residuals.pose_rows): per row m of R, the spline's rotation (3, 3) and position
 * (3), the measured pose (4, 4) and the row's weights (6); residual (6) = [(p - p_m) / s_p,
 * log(R_m^T R) / s_r] times the weights, and with d_outputs not NULL its Jacobian (6, 6) in the spline
 * outputs [e, p] (R = R_0 (I + [e]x)): [[0, I / s_p], [J_r^-1(log(R_m^T R)) / s_r, 0]], rows times the
 * weights. J_r^-1 as lie.right_jacobian_inverse_so3: its series below theta^2 = 1e-2. */
int torchspline_pose_residuals(int64_t rows, int threads, const double *rotation, const double *position, const double *measured,
                               const double *weight, double sigma_p, double sigma_r, double *residual, double *d_outputs) {
    if (rows < 0 || !(sigma_p > 0.0) || !(sigma_r > 0.0)) return 1;
#pragma omp parallel for schedule(static) num_threads(threads > 0 ? threads : 1)
    for (int64_t m = 0; m < rows; m++) {
        const double *r = rotation + m * 9, *p = position + m * 3, *t = measured + m * 16, *wt = weight + m * 6;
        double e[9], w[3];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) e[i * 3 + j] = t[i] * r[j] + t[4 + i] * r[3 + j] + t[8 + i] * r[6 + j];
        log_so3(e, w);
        double *res = residual + m * 6;
        double rot[3];
        for (int i = 0; i < 3; i++) {
            rot[i] = w[i] / sigma_r;
            res[i] = (p[i] - t[i * 4 + 3]) / sigma_p * wt[i];
            res[3 + i] = rot[i] * wt[3 + i];
        }
        if (d_outputs == NULL) continue;
        const double o[3] = {rot[0] * sigma_r, rot[1] * sigma_r, rot[2] * sigma_r};
        double jr[9];
        right_jacobian_inverse_so3(o, jr);
        double *d = d_outputs + m * 36;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                d[i * 6 + j] = 0.0;                                          /* position rows: e */
                d[i * 6 + 3 + j] = (i == j ? 1.0 / sigma_p : 0.0) * wt[i];  /* position rows: p */
                d[(3 + i) * 6 + j] = jr[i * 3 + j] / sigma_r * wt[3 + i];    /* rotation rows: e */
                d[(3 + i) * 6 + 3 + j] = 0.0;                                /* rotation rows: p */
            }
    }
    return 0;
}
