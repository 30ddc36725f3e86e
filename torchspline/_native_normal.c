/* Gauss-Newton sums of residual rows into a block-banded system, float64: what
 * torchspline/solvers/_system.py's _linearise adds per term through solvers.banded.SegmentBins
 * (J^T J, J^T r, J^T J_g) and its einsums (J_g^T J_g, J_g^T r), in one pass over the rows.
 *
 * B batch elements of R rows each (rows b R ... (b + 1) R - 1 belong to element b). Row m has d
 * residuals r (B R, d), a Jacobian J (B R, d, w) with respect to the w = 6 N parameters of control
 * poses segment[m] ... segment[m] + N - 1 of its element, and g_cols global columns J_g (B R, d, G)
 * (G may be 0). Added in place: band (B, K, N, 6, 6) (BlockBandedMatrix: band[k, j] the block at
 * block-row k, block-column k + j), grad (B, 6 K), border (B, 6 K, G), corner (B, G, G), grad_g (B, G).
 *
 * Consecutive rows of one segment are summed into one local Gram matrix of [J | J_g | r] first (all
 * five sums in one), added to the outputs once per run of the segment (the solvers' rows come in time
 * order, so a run is a segment's rows).
 * With B at least the thread count, each thread takes whole batch elements; with fewer elements
 * (one sequence), each element's rows are split between the threads, each summing into its own copy
 * of the knots its rows reach, and the copies are added in thread order (so results repeat exactly).
 */
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#include "_native_common.h"

#define MAX_OUTPUTS 18 /* n = 6 (1 + derivatives) */

typedef struct {
    int64_t knots;
    int order, d, w, g;
} Sizes;

/* Outputs for knots first_knot ... of one element (pointers already offset to that element). */
typedef struct {
    double *band, *grad, *border, *corner, *grad_g;
    int64_t first_knot;
} Target;

/* A row's d residuals go into the scratch matrix a as d rows [J | J_g | r] of width W = w + G + 1
 * (padded with zeros to P, a multiple of 4); gram_update adds a^T a to gram (P x P, upper triangle in
 * 4 x 8 tiles), which holds J^T J, J^T J_g, J^T r, J_g^T J_g and J_g^T r of the rows since the last
 * flush. Each tile stays in registers over all the scratch rows. Against adding each residual's
 * rank-one updates to separate w x w, w, w x G and G x G sums in turn, on the 2-core CI VM: 8 x 1024
 * rows with d = 6, w = 24, G = 15 (benchmarks/native_kernels.py's "Gauss-Newton sums") in 7.1 against
 * 18.1 ms on one thread and 4.6 against 15.9 ms on two (medians of 30, alternating). */
#define SCRATCH_ROWS 64

typedef struct {
    double *gram, *a;  /* P x P, and SCRATCH_ROWS (at least d) rows of P */
    double *local;     /* n x w: the Jacobians of query `cached` when they are computed here */
    int64_t cached;
    int width, padded, filled, capacity;
} Local;

/* Where a row's Jacobian J (d x w) comes from: jac (B R, d, w), or with jac NULL the chain rule
 * J = d_out[m] (d x k) d_local[query[m]][outputs] (k x w) through the spline outputs' Jacobians
 * d_local (Q, n, w), so that the per-row product is never stored; with d_local NULL too, each query's
 * d_local is computed here from the spline's inputs (spline), so that it is never stored either (or,
 * for a row of its own query, not at all: row_jacobian). */
typedef struct {
    const double *jac, *d_out, *d_local;
    const int64_t *outputs, *query;
    const SplineQueries *spline;
    int k, n;
    int64_t total; /* rows, all elements together */
} Rows;

/* Row m's Jacobian into d rows of `out`, `stride` apart (columns 0 ... w - 1). A row whose query no
 * neighbouring row shares (an IMU sample, a pose, a rolling-shutter corner), with d_local deferred and d
 * at most TORCHSPLINE_REVERSE_ROWS, gets its d rows by torchspline_spline_query_rows, backwards through
 * the spline's recurrences, instead of the query's n x 6 N Jacobians times d_out. */
static void row_jacobian(const Sizes *z, const Rows *rows, int64_t m, Local *loc, double *out, int stride) {
    const int d = z->d, w = z->w;
    if (rows->jac != NULL) {
        for (int a = 0; a < d; a++) memcpy(out + a * stride, rows->jac + (m * d + a) * w, sizeof(double) * w);
        return;
    }
    const double *dm = rows->d_out + m * d * rows->k, *local;
    if (rows->d_local == NULL && d <= TORCHSPLINE_REVERSE_ROWS && (m == 0 || rows->query[m - 1] != rows->query[m]) &&
        (m + 1 == rows->total || rows->query[m + 1] != rows->query[m])) {
        double y[TORCHSPLINE_REVERSE_ROWS * MAX_OUTPUTS] = {0};
        for (int a = 0; a < d; a++)
            for (int c = 0; c < rows->k; c++) y[a * rows->n + rows->outputs[c]] += dm[a * rows->k + c];
        torchspline_spline_query_rows(rows->spline, rows->query[m], d, y, out, stride);
        return;
    }
    if (rows->d_local != NULL) {
        local = rows->d_local + rows->query[m] * rows->n * w;
    } else { /* consecutive rows of one query (a frame's corners) compute it once */
        if (loc->cached != rows->query[m]) {
            double rotation[9], value[MAX_OUTPUTS], time[MAX_OUTPUTS];
            torchspline_spline_query(rows->spline, rows->query[m], rotation, value, loc->local, time);
            loc->cached = rows->query[m];
        }
        local = loc->local;
    }
    for (int a = 0; a < d; a++) {
        double *dst = out + a * stride;
        memset(dst, 0, sizeof(double) * w);
        for (int c = 0; c < rows->k; c++) {
            const double f = dm[a * rows->k + c];
            if (f == 0.0) continue; /* never reads an output this row does not depend on */
            const double *src = local + rows->outputs[c] * w;
            for (int e = 0; e < w; e++) dst[e] += f * src[e];
        }
    }
}

static inline v4 load4(const double *p) {
    v4 x;
    memcpy(&x, p, sizeof x);
    return x;
}

static inline void add4(double *p, v4 x) {
    v4 y;
    memcpy(&y, p, sizeof y);
    y += x;
    memcpy(p, &y, sizeof y);
}

/* gram += a^T a over the filled scratch rows, for the tiles at or above the diagonal. */
static void gram_update(Local *loc) {
    const int p = loc->padded, rows = loc->filled;
    const double *a = loc->a;
    for (int i0 = 0; i0 < p; i0 += 4) {
        for (int j0 = i0; j0 < p; j0 += 8) {
            if (j0 + 8 <= p) {
                v4 s00 = {0}, s01 = {0}, s10 = {0}, s11 = {0}, s20 = {0}, s21 = {0}, s30 = {0}, s31 = {0};
                for (int r = 0; r < rows; r++) {
                    const double *ar = a + r * p;
                    const v4 x0 = load4(ar + j0), x1 = load4(ar + j0 + 4);
                    const double b0 = ar[i0], b1 = ar[i0 + 1], b2 = ar[i0 + 2], b3 = ar[i0 + 3];
                    s00 += b0 * x0, s01 += b0 * x1, s10 += b1 * x0, s11 += b1 * x1;
                    s20 += b2 * x0, s21 += b2 * x1, s30 += b3 * x0, s31 += b3 * x1;
                }
                double *g = loc->gram + i0 * p + j0;
                add4(g, s00), add4(g + 4, s01), add4(g + p, s10), add4(g + p + 4, s11);
                add4(g + 2 * p, s20), add4(g + 2 * p + 4, s21), add4(g + 3 * p, s30), add4(g + 3 * p + 4, s31);
            } else { /* the last 4 columns */
                v4 s0 = {0}, s1 = {0}, s2 = {0}, s3 = {0};
                for (int r = 0; r < rows; r++) {
                    const double *ar = a + r * p;
                    const v4 x = load4(ar + j0);
                    s0 += ar[i0] * x, s1 += ar[i0 + 1] * x, s2 += ar[i0 + 2] * x, s3 += ar[i0 + 3] * x;
                }
                double *g = loc->gram + i0 * p + j0;
                add4(g, s0), add4(g + p, s1), add4(g + 2 * p, s2), add4(g + 3 * p, s3);
            }
        }
    }
    loc->filled = 0;
}

/* Entry (i, j) of the symmetric gram, from its upper triangle. */
static inline double gram_at(const Local *loc, int i, int j) {
    return i <= j ? loc->gram[i * loc->padded + j] : loc->gram[j * loc->padded + i];
}

static void flush(const Sizes *z, Local *loc, int64_t segment, Target *t) {
    const int w = z->w, g = z->g, n = z->order, r = w + g;
    gram_update(loc);
    const int64_t k0 = segment - t->first_knot;
    for (int i = 0; i < n; i++) {
        for (int j = i; j < n; j++) {
            double *block = t->band + ((k0 + i) * n + (j - i)) * 36;
            for (int a = 0; a < 6; a++)
                for (int e = 0; e < 6; e++) block[a * 6 + e] += gram_at(loc, 6 * i + a, 6 * j + e);
        }
    }
    for (int i = 0; i < w; i++) t->grad[k0 * 6 + i] += gram_at(loc, i, r);
    for (int i = 0; i < w; i++)
        for (int c = 0; c < g; c++) t->border[(k0 * 6 + i) * g + c] += gram_at(loc, i, w + c);
    for (int i = 0; i < g; i++) {
        for (int c = 0; c < g; c++) t->corner[i * g + c] += gram_at(loc, w + i, w + c);
        t->grad_g[i] += gram_at(loc, w + i, r);
    }
    memset(loc->gram, 0, sizeof(double) * loc->padded * loc->padded);
}

/* Rows first ... last - 1 of one element into t. */
static void rows_into(const Sizes *z, int64_t first, int64_t last, const int64_t *segment, const Rows *jacobians, const double *residual,
                      const double *jac_g, Target *t, Local *loc) {
    const int d = z->d, w = z->w, g = z->g, p = loc->padded;
    int64_t current = -1;
    for (int64_t m = first; m < last; m++) {
        const int64_t s = segment[m];
        if (s != current) {
            if (current >= 0) flush(z, loc, current, t);
            current = s;
        }
        if (loc->filled + d > loc->capacity) gram_update(loc);
        double *out = loc->a + loc->filled * p;
        row_jacobian(z, jacobians, m, loc, out, p);
        for (int a = 0; a < d; a++) {
            if (g > 0) memcpy(out + a * p + w, jac_g + (m * d + a) * g, sizeof(double) * g);
            out[a * p + w + g] = residual[m * d + a];
        }
        loc->filled += d;
    }
    if (current >= 0) flush(z, loc, current, t);
}

static int local_alloc(const Sizes *z, Local *loc) {
    loc->width = z->w + z->g + 1;
    loc->padded = (loc->width + 3) / 4 * 4;
    loc->capacity = z->d > SCRATCH_ROWS ? z->d : SCRATCH_ROWS;
    loc->filled = 0;
    loc->cached = -1;
    const size_t p = (size_t)loc->padded;
    /* zeroed: the scratch rows' padding columns are never written */
    loc->gram = calloc(p * p + (size_t)loc->capacity * p + MAX_OUTPUTS * (size_t)z->w, sizeof(double));
    if (loc->gram == NULL) return 0;
    loc->a = loc->gram + p * p;
    loc->local = loc->a + (size_t)loc->capacity * p;
    return 1;
}

/* jac (B R, d, 6 N), or with jac NULL d_out (B R, d, k), d_local (Q, n, 6 N) or with d_local NULL the
 * spline's queries (Q of them, n outputs, 6 N columns), outputs (k,) and query (B R,) (Rows). Returns
 * 0, 1 for bad sizes, 2 when scratch memory could not be allocated, 3 for a segment outside
 * [0, K - N], 4 for an output outside [0, n) or a query outside [0, Q). */
int torchspline_normal_equations(int64_t batch, int64_t rows, int64_t knots, int order, int d, int g, int threads, int k, int n, int64_t queries,
                                 const int64_t *segment, const double *jac, const double *d_out, const double *d_local,
                                 const SplineQueries *spline, const int64_t *outputs, const int64_t *query, const double *residual,
                                 const double *jac_g, double *band, double *grad, double *border, double *corner, double *grad_g) {
    if (batch < 0 || rows < 0 || order < 1 || knots < order || d < 1 || g < 0) return 1;
    if (jac == NULL && (k < 1 || n < 1 || queries < 0 || d_out == NULL || outputs == NULL || query == NULL)) return 1;
    if (jac == NULL && d_local == NULL &&
        (spline == NULL || spline->queries != queries || 6 * (1 + spline->derivatives) != n || n > MAX_OUTPUTS || spline->steps + 1 != order ||
         spline->knots != knots))
        return 1;
    for (int64_t m = 0; m < batch * rows; m++)
        if (segment[m] < 0 || segment[m] > knots - order) return 3;
    if (jac == NULL) {
        for (int c = 0; c < k; c++)
            if (outputs[c] < 0 || outputs[c] >= n) return 4;
        for (int64_t m = 0; m < batch * rows; m++)
            if (query[m] < 0 || query[m] >= queries) return 4;
    }
    const Rows jacobians = {jac, d_out, d_local, outputs, query, spline, k, n, batch * rows};
    const Sizes z = {knots, order, d, 6 * order, g};
    const int64_t band_size = knots * order * 36, grad_size = knots * 6;
    if (threads < 1) threads = 1;
    int failed = 0;
    if (batch >= threads || rows < 2 * threads) {
#pragma omp parallel num_threads(threads)
        {
            Local loc;
            if (!local_alloc(&z, &loc)) {
#pragma omp atomic write
                failed = 1;
            }
#pragma omp for schedule(dynamic)
            for (int64_t b = 0; b < batch; b++) {
                if (loc.gram == NULL) continue;
                Target t = {band + b * band_size, grad + b * grad_size, border + b * grad_size * g, corner + b * g * g, grad_g + b * g, 0};
                rows_into(&z, b * rows, (b + 1) * rows, segment, &jacobians, residual, jac_g, &t, &loc);
            }
            free(loc.gram);
        }
        return failed ? 2 : 0;
    }
    /* Fewer elements than threads: each element's rows split between the threads. */
    for (int64_t b = 0; b < batch; b++) {
        Target out = {band + b * band_size, grad + b * grad_size, border + b * grad_size * g, corner + b * g * g, grad_g + b * g, 0};
        double **copies = calloc(threads, sizeof(double *));
        int64_t *first_knot = calloc(threads, sizeof(int64_t)), *span = calloc(threads, sizeof(int64_t));
        if (copies == NULL || first_knot == NULL || span == NULL) {  /* out of memory: before any write */
            free(copies);
            free(first_knot);
            free(span);
            return 2;
        }
#pragma omp parallel num_threads(threads)
        {
#ifdef _OPENMP
            const int id = omp_get_thread_num(), count = omp_get_num_threads();
#else
            const int id = 0, count = 1;
#endif
            const int64_t first = b * rows + rows * id / count, last = b * rows + rows * (id + 1) / count;
            int64_t low = knots, high = -1;
            for (int64_t m = first; m < last; m++) {
                if (segment[m] < low) low = segment[m];
                if (segment[m] > high) high = segment[m];
            }
            Local loc;
            const int have_local = local_alloc(&z, &loc);
            double *copy = NULL;
            if (high >= low) {
                const int64_t reach = high - low + order; /* knots low ... high + N - 1 */
                copy = calloc(reach * (order * 36 + 6 + 6 * (int64_t)g) + (int64_t)g * g + g, sizeof(double));
                first_knot[id] = low;
                span[id] = reach;
            }
            if (!have_local || (high >= low && copy == NULL)) {
#pragma omp atomic write
                failed = 1;
            } else if (copy != NULL) {
                const int64_t reach = span[id];
                Target t = {copy, copy + reach * order * 36, copy + reach * (order * 36 + 6), copy + reach * (order * 36 + 6 + 6 * (int64_t)g),
                            copy + reach * (order * 36 + 6 + 6 * (int64_t)g) + (int64_t)g * g, low};
                rows_into(&z, first, last, segment, &jacobians, residual, jac_g, &t, &loc);
            }
            copies[id] = copy;
            free(loc.gram);
        }
        if (!failed) {
            for (int id = 0; id < threads; id++) {
                const double *copy = copies[id];
                if (copy == NULL) continue;
                const int64_t reach = span[id], k0 = first_knot[id];
                const double *c_band = copy, *c_grad = copy + reach * order * 36, *c_border = c_grad + reach * 6;
                const double *c_corner = c_border + reach * 6 * (int64_t)g, *c_grad_g = c_corner + (int64_t)g * g;
                /* k0 + reach <= K, since segments lie in [0, K - N]. */
                for (int64_t i = 0; i < reach * order * 36; i++) out.band[k0 * order * 36 + i] += c_band[i];
                for (int64_t i = 0; i < reach * 6; i++) out.grad[k0 * 6 + i] += c_grad[i];
                for (int64_t i = 0; i < reach * 6 * (int64_t)g; i++) out.border[k0 * 6 * g + i] += c_border[i];
                for (int64_t i = 0; i < (int64_t)g * g; i++) out.corner[i] += c_corner[i];
                for (int64_t i = 0; i < g; i++) out.grad_g[i] += c_grad_g[i];
            }
        }
        if (copies != NULL)
            for (int id = 0; id < threads; id++) free(copies[id]);
        free(copies);
        free(first_knot);
        free(span);
        if (failed) return 2;
    }
    return 0;
}
