/* Cholesky factorisation and solve of symmetric positive-definite block-banded matrices, float64,
 * one batch element per loop iteration: torchspline/solvers/banded.py's block_banded_cholesky_ex and
 * block_banded_solve_columns, for the matrix stored as solvers.banded.BlockBandedMatrix stores it.
 *
 * band (B, K, W, b, b): band[k, m] is the block at block-row k, block-column k + m (ignored where
 * k + m >= K). As a scalar matrix of n = K b rows its upper band is p = W b - 1 wide, and so is the
 * upper Cholesky factor U (H = U^T U), kept as u[i (p + 1) + d] = U[i, i + d]: n (p + 1) doubles per
 * batch element. rhs and x (B, n, C): C right-hand sides as columns (row-major, so a row's columns are
 * contiguous). ok (B,): 1 where the matrix is positive definite, else 0 and that element's x is NaN.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

/* H[i, j] for j >= i, read from the block band. */
static double band_entry(const double *band, int64_t knots, int width, int block, int64_t i, int64_t j) {
    const int64_t k = i / block, kc = j / block, m = kc - k;
    if (m >= width || kc >= knots) return 0.0;
    return band[((k * width + m) * block + i % block) * block + j % block];
}

/* U of H, row by row: U[i, j] = (H[i, j] - sum_k U[k, i] U[k, j]) / U[i, i] over k < i within the band.
 * Returns 0 when a pivot is not positive (or not finite). */
static int factorise(const double *band, int64_t knots, int width, int block, double *u) {
    const int64_t n = knots * block, p = (int64_t)width * block - 1, stride = p + 1;
    for (int64_t i = 0; i < n; i++) {
        const int64_t first = i - p > 0 ? i - p : 0;
        for (int64_t d = 0; d <= p && i + d < n; d++) {
            const int64_t j = i + d;
            double s = band_entry(band, knots, width, block, i, j);
            /* U[k, i] U[k, j] is non-zero only for k >= j - p (and k >= i - p). */
            for (int64_t k = j - p > first ? j - p : first; k < i; k++) s -= u[k * stride + (i - k)] * u[k * stride + (j - k)];
            if (d == 0) {
                if (!(s > 0.0) || !isfinite(s)) return 0;
                u[i * stride] = sqrt(s);
            } else {
                u[i * stride + d] = s / u[i * stride];
            }
        }
    }
    return 1;
}

/* x = H^-1 rhs from U: U^T y = rhs forwards, then U x = y backwards, C columns at a time. */
static void substitute(const double *u, int64_t n, int64_t p, int64_t columns, const double *rhs, double *x) {
    const int64_t stride = p + 1;
    for (int64_t i = 0; i < n; i++) {
        double *xi = x + i * columns;
        for (int64_t c = 0; c < columns; c++) xi[c] = rhs[i * columns + c];
        for (int64_t k = i - p > 0 ? i - p : 0; k < i; k++) {
            const double f = u[k * stride + (i - k)];
            const double *xk = x + k * columns;
            for (int64_t c = 0; c < columns; c++) xi[c] -= f * xk[c];
        }
        const double pivot = u[i * stride];
        for (int64_t c = 0; c < columns; c++) xi[c] /= pivot;
    }
    for (int64_t i = n - 1; i >= 0; i--) {
        double *xi = x + i * columns;
        for (int64_t d = 1; d <= p && i + d < n; d++) {
            const double f = u[i * stride + d];
            const double *xj = x + (i + d) * columns;
            for (int64_t c = 0; c < columns; c++) xi[c] -= f * xj[c];
        }
        const double pivot = u[i * stride];
        for (int64_t c = 0; c < columns; c++) xi[c] /= pivot;
    }
}

/* Returns 0, or 1 for bad sizes, 2 when the workspace could not be allocated. */
int torchspline_banded_solve(int64_t batch, int64_t knots, int width, int block, int64_t columns, int threads, const double *band,
                             const double *rhs, double *x, int64_t *ok) {
    if (batch < 0 || knots < 1 || width < 1 || block < 1 || columns < 1) return 1;
    const int64_t n = knots * block, p = (int64_t)width * block - 1;
    int failed = 0;
#pragma omp parallel num_threads(threads > 0 ? threads : 1)
    {
        double *u = malloc(sizeof(double) * n * (p + 1));
        if (u == NULL) {
#pragma omp atomic write
            failed = 1;
        }
#pragma omp for schedule(dynamic)
        for (int64_t e = 0; e < batch; e++) {
            if (u == NULL) continue;
            const double *element = band + e * knots * width * block * block;
            double *out = x + e * n * columns;
            ok[e] = factorise(element, knots, width, block, u);
            if (ok[e]) {
                substitute(u, n, p, columns, rhs + e * n * columns, out);
            } else {
                for (int64_t i = 0; i < n * columns; i++) out[i] = NAN;
            }
        }
        free(u);
    }
    return failed ? 2 : 0;
}
