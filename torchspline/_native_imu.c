/* The IMU term's residuals and closed-form Jacobians, one sample per loop iteration, float64: the
 * formulas of torchspline/imu.py's ImuModel.linearised_residuals (its docstring has the mathematics),
 * with the rows' constant weights applied as TermLinearisation.scaled applies them.
 *
 * Per sample m of B R samples (batch element m / R): the spline's R_world_body (3, 3), body angular
 * velocity and acceleration, world acceleration (3 each), the measured gyroscope and accelerometer
 * (3 each) and the row weights (6). Per batch element: R_body_imu (3, 3), the lever (the IMU's
 * position in the body, 3), gravity (3), the biases (3 each), the left Jacobian J_l(phi) of the
 * extrinsic's tangent (6, 6; NULL when the extrinsic is not estimated) and the gravity's Jacobian in
 * its parameter (3, G; NULL when gravity is not estimated). Outputs per sample: the residual (6:
 * gyroscope, accelerometer), the Jacobian in the spline outputs [e, omega, alpha, a] (6, 12), in the
 * extrinsic's tangent (6, 6), in gravity's parameter (6, G) and in each bias (6, 3); with d_outputs
 * NULL the residuals only (a cost evaluation).
 */
#include <stddef.h>
#include <string.h>

#include "_native_common.h"

/* out (3 x cols) = a (3 x 3) x b (3 x cols). */
static void mul3n(const double *a, const double *b, double *out, int cols) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < cols; j++) out[i * cols + j] = a[i * 3] * b[j] + a[i * 3 + 1] * b[cols + j] + a[i * 3 + 2] * b[2 * cols + j];
}

int torchspline_imu_linearised(int64_t batch, int64_t rows, int gravity_cols, int threads, const double *rotation, const double *omega_body,
                               const double *alpha_body, const double *acceleration_world, const double *gyroscope,
                               const double *accelerometer, const double *weight, const double *rotation_bi, const double *lever,
                               const double *gravity, const double *bias_g, const double *bias_a, const double *left,
                               const double *gravity_jacobian, double sigma_g, double sigma_a, double *residual, double *d_outputs,
                               double *d_extrinsic, double *d_gravity, double *d_bias_g, double *d_bias_a) {
    if (batch < 0 || rows < 0 || gravity_cols < 0 || gravity_cols > 3 || !(sigma_g > 0.0) || !(sigma_a > 0.0)) return 1;
    const int64_t samples = batch * rows;
#pragma omp parallel for schedule(static) num_threads(threads > 0 ? threads : 1)
    for (int64_t m = 0; m < samples; m++) {
        const int64_t b = m / rows;
        const double *r_wb = rotation + m * 9, *w = omega_body + m * 3, *al = alpha_body + m * 3, *acc = acceleration_world + m * 3;
        const double *r = lever + b * 3, *g = gravity + b * 3, *rbi = rotation_bi + b * 9, *wt = weight + m * 6;
        double r_ib[9], r_wb_t[9];
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                r_ib[i * 3 + j] = rbi[j * 3 + i];
                r_wb_t[i * 3 + j] = r_wb[j * 3 + i];
            }
        /* c = alpha x r + omega x (omega x r), y = R^T (a + R c - g) (in the torch code's order, so that
         * the residuals agree to the last bits), z = R^T (a - g). */
        double diff[3] = {acc[0] - g[0], acc[1] - g[1], acc[2] - g[2]}, z[3], wr[3], ar[3], wwr[3], c[3], y[3], moved[3], rc[3];
        mat_t_vec3(r_wb, diff, z);
        cross(w, r, wr);
        cross(al, r, ar);
        cross(w, wr, wwr);
        for (int i = 0; i < 3; i++) c[i] = ar[i] + wwr[i];
        mat_vec3(r_wb, c, rc);
        for (int i = 0; i < 3; i++) moved[i] = acc[i] + rc[i] - g[i];
        mat_t_vec3(r_wb, moved, y);
        double *res = residual + m * 6;
        double pg[3], pa[3];
        mat_vec3(r_ib, w, pg);
        mat_vec3(r_ib, y, pa);
        for (int i = 0; i < 3; i++) {
            res[i] = (pg[i] + bias_g[b * 3 + i] - gyroscope[m * 3 + i]) / sigma_g * wt[i];
            res[3 + i] = (pa[i] + bias_a[b * 3 + i] - accelerometer[m * 3 + i]) / sigma_a * wt[3 + i];
        }
        if (d_outputs == NULL) continue; /* residuals only */
        /* d_outputs: gyroscope rows [0, R_ib / s_g, 0, 0]; accelerometer rows [R_ib [z]x, -R_ib ([w x r]x +
         * [w]x [r]x), -R_ib [r]x, R_ib R^T] / s_a. */
        double hat_z[9], hat_wr[9], hat_w[9], hat_r[9], wr_plus[9], t1[9], accel_e[9], accel_w[9], accel_al[9], d_acc[9];
        hat(z, hat_z);
        hat(wr, hat_wr);
        hat(w, hat_w);
        hat(r, hat_r);
        mul33(hat_w, hat_r, t1);
        for (int i = 0; i < 9; i++) wr_plus[i] = hat_wr[i] + t1[i];
        mul33(r_ib, hat_z, accel_e);
        mul33(r_ib, wr_plus, accel_w);
        mul33(r_ib, hat_r, accel_al);
        mul33(r_ib, r_wb_t, d_acc);
        double *dout = d_outputs + m * 72;
        memset(dout, 0, sizeof(double) * 72);
        for (int i = 0; i < 3; i++) {
            const double fg = wt[i] / sigma_g, fa = wt[3 + i] / sigma_a;
            for (int j = 0; j < 3; j++) {
                dout[i * 12 + 3 + j] = r_ib[i * 3 + j] * fg;
                dout[(3 + i) * 12 + j] = accel_e[i * 3 + j] * fa;
                dout[(3 + i) * 12 + 3 + j] = -accel_w[i * 3 + j] * fa;
                dout[(3 + i) * 12 + 6 + j] = -accel_al[i * 3 + j] * fa;
                dout[(3 + i) * 12 + 9 + j] = d_acc[i * 3 + j] * fa;
            }
        }
        if (left != NULL) {
            /* eps = J_l[3:, :], gyro: R_ib [w]x eps / s_g; accel: (R_ib [y]x eps + d_lever (J_l[:3, :] -
             * [r]x eps)) / s_a with d_lever = R_ib ([alpha]x + [w]x^2). */
            const double *jl = left + b * 36, *eps = jl + 18;
            double hat_y[9], hat_al[9], ww[9], lever_part[9], t2[9], t3[9], d_lever[9];
            double ge[18], ye[18], re[18], shifted[18], lever_e[18];
            hat(y, hat_y);
            hat(al, hat_al);
            mul33(hat_w, hat_w, ww);
            for (int i = 0; i < 9; i++) lever_part[i] = hat_al[i] + ww[i];
            mul33(r_ib, lever_part, d_lever);
            mul33(r_ib, hat_w, t2);
            mul33(r_ib, hat_y, t3);
            mul3n(t2, eps, ge, 6);
            mul3n(t3, eps, ye, 6);
            mul3n(hat_r, eps, re, 6);
            for (int i = 0; i < 18; i++) shifted[i] = jl[i] - re[i];
            mul3n(d_lever, shifted, lever_e, 6);
            double *dext = d_extrinsic + m * 36;
            for (int i = 0; i < 3; i++) {
                const double fg = wt[i] / sigma_g, fa = wt[3 + i] / sigma_a;
                for (int j = 0; j < 6; j++) {
                    dext[i * 6 + j] = ge[i * 6 + j] * fg;
                    dext[(3 + i) * 6 + j] = (ye[i * 6 + j] + lever_e[i * 6 + j]) * fa;
                }
            }
        }
        if (gravity_jacobian != NULL && gravity_cols > 0) {
            const double *gj = gravity_jacobian + b * 3 * gravity_cols;
            double *dg = d_gravity + m * 6 * gravity_cols;
            for (int i = 0; i < 3; i++) {
                const double fa = wt[3 + i] / sigma_a;
                for (int j = 0; j < gravity_cols; j++) {
                    double s = 0.0;
                    for (int k = 0; k < 3; k++) s += d_acc[i * 3 + k] * gj[k * gravity_cols + j];
                    dg[i * gravity_cols + j] = 0.0;
                    dg[(3 + i) * gravity_cols + j] = -s * fa;
                }
            }
        }
        double *dbg = d_bias_g + m * 18, *dba = d_bias_a + m * 18;
        memset(dbg, 0, sizeof(double) * 18);
        memset(dba, 0, sizeof(double) * 18);
        for (int i = 0; i < 3; i++) {
            dbg[i * 3 + i] = wt[i] / sigma_g;
            dba[(3 + i) * 3 + i] = wt[3 + i] / sigma_a;
        }
    }
    return 0;
}
