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
 * Consecutive rows of one segment are summed into a local w x w matrix first and added to the band
 * once per run of the segment (the solvers' rows come in time order, so a run is a segment's rows).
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
    long knots;
    int order, d, w, g;
} Sizes;

/* Outputs for knots first_knot ... of one element (pointers already offset to that element). */
typedef struct {
    double *band, *grad, *border, *corner, *grad_g;
    long first_knot;
} Target;

typedef struct {
    double *h, *v, *c, *j; /* w x w, w, w x G, and one row's d x w Jacobian when it is chained */
    double *local;         /* n x w: the Jacobians of query `cached` when they are computed here */
    long cached;
} Local;

/* Where a row's Jacobian J (d x w) comes from: jac (B R, d, w), or with jac NULL the chain rule
 * J = d_out[m] (d x k) d_local[query[m]][outputs] (k x w) through the spline outputs' Jacobians
 * d_local (Q, n, w), so that the per-row product is never stored; with d_local NULL too, each query's
 * d_local is computed here from the spline's inputs (spline), so that it is never stored either. */
typedef struct {
    const double *jac, *d_out, *d_local;
    const long *outputs, *query;
    const SplineQueries *spline;
    int k, n;
} Rows;

static const double *row_jacobian(const Sizes *z, const Rows *rows, long m, Local *loc) {
    const int d = z->d, w = z->w;
    if (rows->jac != NULL) return rows->jac + m * d * w;
    const double *dm = rows->d_out + m * d * rows->k, *local;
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
    double *j = loc->j;
    memset(j, 0, sizeof(double) * d * w);
    for (int a = 0; a < d; a++)
        for (int c = 0; c < rows->k; c++) {
            const double f = dm[a * rows->k + c];
            if (f == 0.0) continue;
            const double *src = local + rows->outputs[c] * w;
            double *dst = j + a * w;
            for (int e = 0; e < w; e++) dst[e] += f * src[e];
        }
    return j;
}

static void flush(const Sizes *z, Local *loc, long segment, Target *t) {
    const int w = z->w, g = z->g, n = z->order;
    const long k0 = segment - t->first_knot;
    for (int i = 0; i < n; i++) {
        for (int j = i; j < n; j++) {
            double *block = t->band + ((k0 + i) * n + (j - i)) * 36;
            for (int a = 0; a < 6; a++)
                for (int e = 0; e < 6; e++) block[a * 6 + e] += loc->h[(6 * i + a) * w + 6 * j + e];
        }
    }
    for (int i = 0; i < w; i++) t->grad[k0 * 6 + i] += loc->v[i];
    if (g > 0)
        for (int i = 0; i < w; i++)
            for (int c = 0; c < g; c++) t->border[(k0 * 6 + i) * g + c] += loc->c[i * g + c];
    memset(loc->h, 0, sizeof(double) * w * w);
    memset(loc->v, 0, sizeof(double) * w);
    if (g > 0) memset(loc->c, 0, sizeof(double) * w * g);
}

/* Rows first ... last - 1 of one element into t. */
static void rows_into(const Sizes *z, long first, long last, const long *segment, const Rows *jacobians, const double *residual,
                      const double *jac_g, Target *t, Local *loc) {
    const int d = z->d, w = z->w, g = z->g;
    long current = -1;
    for (long m = first; m < last; m++) {
        const long s = segment[m];
        if (s != current) {
            if (current >= 0) flush(z, loc, current, t);
            current = s;
        }
        const double *jm = row_jacobian(z, jacobians, m, loc), *rm = residual + m * d, *gm = g > 0 ? jac_g + m * d * g : NULL;
        for (int a = 0; a < d; a++) {
            const double *row = jm + a * w, ra = rm[a];
            const double *grow = g > 0 ? gm + a * g : NULL;
            for (int i = 0; i < w; i++) {
                const double x = row[i];
                if (x == 0.0) continue;
                double *h = loc->h + i * w;
                for (int j = 0; j < w; j++) h[j] += x * row[j];
                loc->v[i] += x * ra;
                if (g > 0) {
                    double *c = loc->c + i * g;
                    for (int j = 0; j < g; j++) c[j] += x * grow[j];
                }
            }
            for (int i = 0; i < g; i++) {
                const double x = grow[i];
                double *corner = t->corner + i * g;
                for (int j = 0; j < g; j++) corner[j] += x * grow[j];
                t->grad_g[i] += x * ra;
            }
        }
    }
    if (current >= 0) flush(z, loc, current, t);
}

static int local_alloc(const Sizes *z, Local *loc) {
    const size_t size = (size_t)z->w * z->w + z->w + (size_t)z->w * (z->g > 0 ? z->g : 1) + (size_t)z->d * z->w + MAX_OUTPUTS * (size_t)z->w;
    loc->h = calloc(size, sizeof(double));
    if (loc->h == NULL) return 0;
    loc->v = loc->h + z->w * z->w;
    loc->c = loc->v + z->w;
    loc->j = loc->c + z->w * (z->g > 0 ? z->g : 1);
    loc->local = loc->j + z->d * z->w;
    loc->cached = -1;
    return 1;
}

/* jac (B R, d, 6 N), or with jac NULL d_out (B R, d, k), d_local (Q, n, 6 N) or with d_local NULL the
 * spline's queries (Q of them, n outputs, 6 N columns), outputs (k,) and query (B R,) (Rows). Returns
 * 0, 1 for bad sizes, 2 when scratch memory could not be allocated, 3 for a segment outside
 * [0, K - N], 4 for an output outside [0, n) or a query outside [0, Q). */
int torchspline_normal_equations(long batch, long rows, long knots, int order, int d, int g, int threads, int k, int n, long queries,
                                 const long *segment, const double *jac, const double *d_out, const double *d_local,
                                 const SplineQueries *spline, const long *outputs, const long *query, const double *residual,
                                 const double *jac_g, double *band, double *grad, double *border, double *corner, double *grad_g) {
    if (batch < 0 || rows < 0 || order < 1 || knots < order || d < 1 || g < 0) return 1;
    if (jac == NULL && (k < 1 || n < 1 || queries < 0 || d_out == NULL || outputs == NULL || query == NULL)) return 1;
    if (jac == NULL && d_local == NULL &&
        (spline == NULL || spline->queries != queries || 6 * (1 + spline->derivatives) != n || n > MAX_OUTPUTS || spline->steps + 1 != order ||
         spline->knots != knots))
        return 1;
    for (long m = 0; m < batch * rows; m++)
        if (segment[m] < 0 || segment[m] > knots - order) return 3;
    if (jac == NULL) {
        for (int c = 0; c < k; c++)
            if (outputs[c] < 0 || outputs[c] >= n) return 4;
        for (long m = 0; m < batch * rows; m++)
            if (query[m] < 0 || query[m] >= queries) return 4;
    }
    const Rows jacobians = {jac, d_out, d_local, outputs, query, spline, k, n};
    const Sizes z = {knots, order, d, 6 * order, g};
    const long band_size = knots * order * 36, grad_size = knots * 6;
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
            for (long b = 0; b < batch; b++) {
                if (loc.h == NULL) continue;
                Target t = {band + b * band_size, grad + b * grad_size, border + b * grad_size * g, corner + b * g * g, grad_g + b * g, 0};
                rows_into(&z, b * rows, (b + 1) * rows, segment, &jacobians, residual, jac_g, &t, &loc);
            }
            free(loc.h);
        }
        return failed ? 2 : 0;
    }
    /* Fewer elements than threads: each element's rows split between the threads. */
    for (long b = 0; b < batch; b++) {
        Target out = {band + b * band_size, grad + b * grad_size, border + b * grad_size * g, corner + b * g * g, grad_g + b * g, 0};
        double **copies = calloc(threads, sizeof(double *));
        long *first_knot = calloc(threads, sizeof(long)), *span = calloc(threads, sizeof(long));
        if (copies == NULL || first_knot == NULL || span == NULL) failed = 1;
#pragma omp parallel num_threads(threads) if (!failed)
        {
#ifdef _OPENMP
            const int id = omp_get_thread_num(), count = omp_get_num_threads();
#else
            const int id = 0, count = 1;
#endif
            const long first = b * rows + rows * id / count, last = b * rows + rows * (id + 1) / count;
            long low = knots, high = -1;
            for (long m = first; m < last; m++) {
                if (segment[m] < low) low = segment[m];
                if (segment[m] > high) high = segment[m];
            }
            Local loc;
            const int have_local = local_alloc(&z, &loc);
            double *copy = NULL;
            if (high >= low) {
                const long reach = high - low + order; /* knots low ... high + N - 1 */
                copy = calloc(reach * (order * 36 + 6 + 6 * (long)g) + (long)g * g + g, sizeof(double));
                first_knot[id] = low;
                span[id] = reach;
            }
            if (!have_local || (high >= low && copy == NULL)) {
#pragma omp atomic write
                failed = 1;
            } else if (copy != NULL) {
                const long reach = span[id];
                Target t = {copy, copy + reach * order * 36, copy + reach * (order * 36 + 6), copy + reach * (order * 36 + 6 + 6 * (long)g),
                            copy + reach * (order * 36 + 6 + 6 * (long)g) + (long)g * g, low};
                rows_into(&z, first, last, segment, &jacobians, residual, jac_g, &t, &loc);
            }
            copies[id] = copy;
            free(loc.h);
        }
        if (!failed) {
            for (int id = 0; id < threads; id++) {
                const double *copy = copies[id];
                if (copy == NULL) continue;
                const long reach = span[id], k0 = first_knot[id];
                const double *c_band = copy, *c_grad = copy + reach * order * 36, *c_border = c_grad + reach * 6;
                const double *c_corner = c_border + reach * 6 * (long)g, *c_grad_g = c_corner + (long)g * g;
                /* k0 + reach <= K, since segments lie in [0, K - N]. */
                for (long i = 0; i < reach * order * 36; i++) out.band[k0 * order * 36 + i] += c_band[i];
                for (long i = 0; i < reach * 6; i++) out.grad[k0 * 6 + i] += c_grad[i];
                for (long i = 0; i < reach * 6 * (long)g; i++) out.border[k0 * 6 * g + i] += c_border[i];
                for (long i = 0; i < (long)g * g; i++) out.corner[i] += c_corner[i];
                for (long i = 0; i < g; i++) out.grad_g[i] += c_grad_g[i];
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
