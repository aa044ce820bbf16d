/* The ray walk of orchardmap.rays in C: ``walk`` is ``rays._walk_py`` operation for operation.
 *
 * Same arguments, same return (voxel steps, rays cut, rays skipped, hits), same clip, same tie
 * rules (x before y before z) and the same IEEE double operations in the same order, so every
 * float32 sum is the same bits as the numba walk's (tests/test_rays.py compares them). It is
 * compiled with -O3 -ffp-contract=off -fwrapv (setup.py): no fused multiply-adds, no fast-math,
 * and int64 arithmetic that wraps as numba's does; -fno-math-errno -fno-trapping-math let the
 * rays' set-up be vectorised and change no value (errno and the exception flags are not read).
 * The accumulators are float32 and every add is done in double and rounded once, as numba
 * types ``float32 += float64``. The set-up of a ray (origin, clip, DDA start) is _walk_py's
 * with its branches as selects, a block of rays at a time (block_start); every operation of
 * the branch _walk_py takes is done, in the same order, and the others' results are not used.
 *
 * Arrays come through the buffer protocol: the ends (N, 3) in any strides (the georeferencing
 * gives them column-major; no copy), the others contiguous. The walk runs without the GIL (the
 * build walks rays on a thread of its own).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef __SSE2__
#include <emmintrin.h>
#endif

/* |x| < 2**62, where floor_f64 takes the truncation's floor. Out of it numba's conversion gives
 * the floor itself below 2**63 and INT64_MIN beyond it (NaN included): a cell outside every
 * grid the walk accepts (|lo| <= 2**50, checked; shape at most 2**40 cells), as x is. */
static inline int in_range(double x)
{
    return x > -4611686018427387904.0 && x < 4611686018427387904.0;
}

static inline double load_f64(const char *p)
{
    double v;
    memcpy(&v, p, sizeof v);
    return v;
}

/* ``0 if seg < 0 else seg`` (NaN and -0.0 kept) without a branch: SSE2's max returns its
 * second operand unless the first is greater, which is this exactly (gcc emits a branch) */
static inline double clamp0(double seg)
{
#ifdef __SSE2__
    return _mm_cvtsd_f64(_mm_max_sd(_mm_setzero_pd(), _mm_set_sd(seg)));
#else
    return seg < 0.0 ? 0.0 : seg;
#endif
}

/* acc[0] += 1, acc[1] += seg, each in double rounded once to float32 */
static inline void add_pair(float *acc, double seg)
{
    acc[0] = (float)((double)acc[0] + 1.0);
    acc[1] = (float)((double)acc[1] + seg);
}

typedef struct {
    const double *time_s;
    double k0, kdt;
    const double *kb; /* (nk, 3) C order */
    int64_t nk;
    const char *end; /* (n, 3) doubles at byte strides es0, es1 */
    Py_ssize_t es0, es1;
    int64_t n;
    const unsigned char *hit;
    double below_m, above_m, reach_m, voxel_m, lim_m;
    int64_t lo[3], shape[3];
    float *acc_pp, *acc_hh;
} walk_args;

/* What the walk of every ray reads: the grid, its box and the clip. */
typedef struct {
    double voxel_m, inv, lim_m, big;
    int64_t nx, ny, nz, lx, ly, lz, syz;
    double bx0, by0, bz0, bx1, by1, bz1;
} grid;

static inline grid grid_of(const walk_args *a)
{
    grid g;
    g.voxel_m = a->voxel_m;
    g.inv = 1.0 / a->voxel_m;
    g.lim_m = a->lim_m;
    g.big = 1e300;
    g.nx = a->shape[0];
    g.ny = a->shape[1];
    g.nz = a->shape[2];
    g.lx = a->lo[0];
    g.ly = a->lo[1];
    g.lz = a->lo[2];
    g.syz = g.ny * g.nz;
    g.bx0 = (double)g.lx * g.voxel_m;
    g.by0 = (double)g.ly * g.voxel_m;
    g.bz0 = (double)g.lz * g.voxel_m;
    g.bx1 = (double)(g.lx + g.nx) * g.voxel_m;
    g.by1 = (double)(g.ly + g.ny) * g.voxel_m;
    g.bz1 = (double)(g.lz + g.nz) * g.voxel_m;
    return g;
}

/* One ray ready to step through the voxels, axes x, y, z: the next face times ``tm``, the
 * time between faces ``td``, the cell steps ``dc`` and the steps ``nl`` it can take before it
 * leaves the grid (``nl0``: their sum at the start), its clipped end ``t1``, its length, the
 * cell it starts in and the one its end is in (-1: none, or clipped), and whether it adds a
 * hit in its last voxel (a plant return, not clipped). */
typedef struct {
    double tm[3], td[3], t1, length;
    int64_t dc[3], nl[3], nl0, cell, end_cell;
    int hit;
} ray_dda;

/* The rays are set up a block at a time, in structure-of-arrays form and without a branch per
 * ray, so that the AVX2 build's compiler walks four rays of the block per instruction through
 * the divisions, square roots and clips (the set-up of one ray after the other, with its
 * branches on the signs of d and its chain of divisions, was about 55 ns a ray, a third of
 * the walk). Then the block's rays are walked one after the other, in their order. */
#define BLOCK 128

/* floor(x) as a double that is numba's ``int(math.floor(x))`` converted back, for x in the
 * range where that conversion holds (|x| < 2**62; -0.0 becomes 0.0, as through the integer);
 * out of it (NaN included) a value outside every grid's cells, as INT64_MIN is. With SSE4.1
 * (the AVX2 build) floor() is one rounding instruction; without it, a libm call per
 * coordinate, so the floor comes from x86-64's truncating conversion instead. */
static inline __attribute__((always_inline)) double floor_f64(double x, int sse41)
{
    if (sse41) {
        return floor(x) + 0.0;
    }
    if (!in_range(x)) {
        return x;
    }
    const int64_t i = (int64_t)x;
    return (double)(i - ((double)i > x));
}

/* ``flags`` of a set-up ray: not skipped, cut before its end (counted), walked, clipped, and
 * its steps positive on x, y, z */
enum { RAY_KEPT = 1, RAY_CUT = 2, RAY_WALKED = 4, RAY_CLIPPED = 8, RAY_PX = 16, RAY_PY = 32,
       RAY_PZ = 64 };

/* A block of set-up rays, axes x, y, z: ``ray_dda``'s fields (the cells and steps left as
 * doubles, exact integers below 2**40) and the inputs they are made from. */
typedef struct {
    double u[BLOCK], ki[BLOCK];                    /* knot coordinate, knot index */
    double ex[BLOCK], ey[BLOCK], ez[BLOCK];        /* ends */
    double ox[BLOCK], oy[BLOCK], oz[BLOCK];        /* origins */
    double tm[3][BLOCK], td[3][BLOCK], t1[BLOCK], length[BLOCK];
    double cell[BLOCK], end_cell[BLOCK], nl[3][BLOCK];
    int64_t flags[BLOCK];
} ray_block;

/* The grid's extent in cells as doubles (|lo| <= 2**50, checked: exact, and so is every
 * comparison of a floored coordinate with them). */
typedef struct {
    double lx, ly, lz, hx, hy, hz, nx, ny, nz;
} grid_f64;

/* The knot index of rays r0 .. r0 + m - 1: ``u = (t - k0) / kdt`` and ``int(floor(u))``
 * clamped to [0, nk - 2] (a u out of int64's range converts to INT64_MIN, so 0). */
static inline __attribute__((always_inline)) void block_knots(const walk_args *a, int64_t r0,
                                                             int m, ray_block *b, int sse41)
{
    const double *restrict tr = a->time_s + r0;
    double *restrict u = b->u, *restrict ki = b->ki;
    const double k0 = a->k0, kdt = a->kdt, last = (double)(a->nk - 2);
    for (int j = 0; j < m; j++) {
        const double uj = (tr[j] - k0) / kdt;
        const double fl = floor_f64(uj, sse41);
        const double kj = fl > last ? last : fl;
        u[j] = uj;
        ki[j] = uj >= 0.0 && uj < 9223372036854775808.0 ? kj : 0.0;
    }
}

/* The ends and origins of the block's rays (the origin interpolated between its two knots,
 * or the one knot) into the block's arrays. */
static inline void block_points(const walk_args *a, int64_t r0, int m, ray_block *b)
{
    const char *e = a->end + r0 * a->es0;
    const Py_ssize_t es0 = a->es0, es1 = a->es1;
    for (int j = 0; j < m; j++, e += es0) {
        b->ex[j] = load_f64(e);
        b->ey[j] = load_f64(e + es1);
        b->ez[j] = load_f64(e + 2 * es1);
    }
    if (a->nk < 2) {
        for (int j = 0; j < m; j++) {
            b->ox[j] = a->kb[0];
            b->oy[j] = a->kb[1];
            b->oz[j] = a->kb[2];
        }
        return;
    }
    for (int j = 0; j < m; j++) {
        const int64_t ki = (int64_t)b->ki[j];
        const double f = b->u[j] - (double)ki;
        const double *k = a->kb + 3 * ki;
        b->ox[j] = k[0] + f * (k[3] - k[0]);
        b->oy[j] = k[1] + f * (k[4] - k[1]);
        b->oz[j] = k[2] + f * (k[5] - k[2]);
    }
}

/* One axis's DDA start, _walk_py's three branches on the sign of the ray's ``d`` as selects:
 * ``f`` the start cell's floored coordinate on this axis, ``c`` its index (of ``n``). A zero
 * ``d`` never steps (its face time 1e300 is never before t1). */
#define AXIS_START(K, D, O, F, C, N)                                                        \
    do {                                                                                    \
        const int pos_ = (D) > 0.0, act_ = pos_ | ((D) < 0.0);                              \
        const double td_ = voxel_m / fabs(D);                                               \
        const double tm_ = (((F) + (pos_ ? 1.0 : 0.0)) * voxel_m - (O)) / (D);             \
        b->td[K][j] = act_ ? td_ : big;                                                     \
        b->tm[K][j] = act_ ? tm_ : big;                                                     \
        b->nl[K][j] = pos_ ? (N) - 1.0 - (C) : (C);                                         \
        flags |= (int64_t)pos_ << (4 + (K));                                                \
    } while (0)

/* t1 = min(t1, q) as Python's min (q replaces it only when strictly less) where ``ACT`` (the
 * ray's d is not zero on the axis) */
#define MIN_WHERE(T1, ACT, Q)                                                               \
    do {                                                                                    \
        const double q_ = (Q);                                                              \
        T1 = (ACT) & (q_ < T1) ? q_ : T1;                                                   \
    } while (0)

/* The block's rays up to their first voxel step (_walk_py's ray loop before its ``while
 * True``), every ray through every operation, the branches of _walk_py as selects: what a
 * ray skipped, of zero length, clipped away or starting outside the grid computes is not
 * used (its flags say so). */
static inline __attribute__((always_inline)) void block_start(const walk_args *a, const grid *g,
                                                             const grid_f64 *gf, int64_t r0,
                                                             int m, ray_block *restrict b,
                                                             int sse41)
{
    const double *restrict tr = a->time_s + r0;
    const double lim_m = g->lim_m, inv = g->inv, voxel_m = g->voxel_m, big = g->big;
    const double below_m = a->below_m, above_m = a->above_m, reach_m = a->reach_m;
    for (int j = 0; j < m; j++) {
        const double exr = b->ex[j], eyr = b->ey[j], ezr = b->ez[j];
        const double ox = b->ox[j], oy = b->oy[j], oz = b->oz[j];
        const int kept = (fabs(exr) < lim_m) & (fabs(eyr) < lim_m) & (fabs(ezr) < lim_m)
                         & (fabs(tr[j]) < INFINITY);
        const double dx = exr - ox, dy = eyr - oy, dz = ezr - oz;
        const double length = sqrt(dx * dx + dy * dy + dz * dz);
        const int px = dx > 0.0, py = dy > 0.0, pz = dz > 0.0;
        const int ax = px | (dx < 0.0), ay = py | (dy < 0.0), az = pz | (dz < 0.0);
        double t1 = 1.0;
        /* the slab's end z_hi = oz + above_m or z_lo = oz - below_m (the same bits as
         * oz + -below_m), one add after the select so that it is not made conditional */
        MIN_WHERE(t1, az, ((oz + (pz ? above_m : -below_m)) - oz) / dz);
        MIN_WHERE(t1, az, ((pz ? g->bz1 : g->bz0) - oz) / dz);
        const double h = sqrt(dx * dx + dy * dy);
        const double tr_m = reach_m / h;
        t1 = h * t1 > reach_m ? tr_m : t1;
        MIN_WHERE(t1, ax, ((px ? g->bx1 : g->bx0) - ox) / dx);
        MIN_WHERE(t1, ay, ((py ? g->by1 : g->by0) - oy) / dy);
        const int started = kept & (length > 0.0) & (t1 > 0.0);
        const int clipped = t1 < 1.0;
        /* the start cell (numba's INT64_MIN out of range: outside the grid) */
        const double fx = floor_f64(ox * inv, sse41), fy = floor_f64(oy * inv, sse41),
                     fz = floor_f64(oz * inv, sse41);
        const int inside = (fx >= gf->lx) & (fx < gf->hx) & (fy >= gf->ly) & (fy < gf->hy)
                           & (fz >= gf->lz) & (fz < gf->hz);
        const double cx = fx - gf->lx, cy = fy - gf->ly, cz = fz - gf->lz;
        /* the end voxel's cell (-1 when outside the grid, or when the ray is clipped) */
        const double gx = floor_f64(exr * inv, sse41), gy = floor_f64(eyr * inv, sse41),
                     gz = floor_f64(ezr * inv, sse41);
        const int end_in = (!clipped) & (gx >= gf->lx) & (gx < gf->hx) & (gy >= gf->ly)
                           & (gy < gf->hy) & (gz >= gf->lz) & (gz < gf->hz);
        const double end_cell = ((gx - gf->lx) * gf->ny + (gy - gf->ly)) * gf->nz + (gz - gf->lz);
        int64_t flags = (int64_t)kept | (int64_t)(started & clipped) << 1
                        | (int64_t)(started & inside) << 2 | (int64_t)clipped << 3;
        AXIS_START(0, dx, ox, fx, cx, gf->nx);
        AXIS_START(1, dy, oy, fy, cy, gf->ny);
        AXIS_START(2, dz, oz, fz, cz, gf->nz);
        b->flags[j] = flags;
        b->end_cell[j] = end_in ? end_cell : -1.0;
        b->cell[j] = (cx * gf->ny + cy) * gf->nz + cz;
        b->t1[j] = t1;
        b->length[j] = length;
    }
}

/* The end of a ray's walk at time ``t`` in ``cell`` with ``nl`` steps left per axis (one of
 * them -1: it left the grid): its last voxel's segment and hit, and its voxel steps (the cell
 * moves, the one out of the grid included, and the last voxel). */
static inline int64_t ray_finish(const ray_dda *d, double t, int64_t cell, int64_t nlx,
                                 int64_t nly, int64_t nlz, float *acc_pp, float *acc_hh)
{
    const int inside = (nlx | nly | nlz) >= 0;
    if (inside) {
        const double seg = clamp0((d->t1 - t) * d->length);
        const uint64_t uc = 2 * (uint64_t)cell;
        add_pair(acc_pp + uc, seg);
        if (d->hit) {
            add_pair(acc_hh + uc, seg);
        }
    }
    return d->nl0 - (nlx + nly + nlz) + inside;
}

/* One voxel step along an axis: the segment up to face time ``TM`` into the current cell,
 * then the cell index moves by ``DC``, or the ray leaves the grid (``NL``: the steps left on
 * this axis before it does). Counting down the steps left instead of bound-testing the
 * axis's index (_walk_py's ``np.uint64(cx) >= unx``, the same test) keeps every value of the
 * loop in a register. */
#define STEP(TM, TD, NL, DC)                                        \
    do {                                                            \
        tn = (TM);                                                  \
        if (tn >= t1 || cell == end_cell) {                         \
            goto done;                                              \
        }                                                           \
        add_pair(acc_pp + 2 * (uint64_t)cell, clamp0((tn - t) * length)); \
        t = tn;                                                     \
        if (--(NL) < 0) {                                           \
            goto done;                                              \
        }                                                           \
        cell += (DC);                                               \
        (TM) += (TD);                                               \
    } while (0)

/* The voxel steps of one ray (_walk_py's ``while True``) from time ``t`` in ``d->cell`` and
 * its end; returns its steps. */
static inline __attribute__((always_inline)) int64_t walk_one(const ray_dda *d, double t,
                                                             float *acc_pp, float *acc_hh)
{
    double tmx = d->tm[0], tmy = d->tm[1], tmz = d->tm[2];
    const double tdx = d->td[0], tdy = d->td[1], tdz = d->td[2], t1 = d->t1,
                 length = d->length;
    const int64_t dcx = d->dc[0], dcy = d->dc[1], dcz = d->dc[2], end_cell = d->end_cell;
    int64_t nlx = d->nl[0], nly = d->nl[1], nlz = d->nl[2], cell = d->cell;
    double tn;
    /* the decision tree of _walk_py: z if strictly first, else y if strictly before x */
    for (;;) {
        if (tmy < tmx) {
            if (tmz < tmy) {
                STEP(tmz, tdz, nlz, dcz);
            } else {
                STEP(tmy, tdy, nly, dcy);
            }
        } else {
            if (tmz < tmx) {
                STEP(tmz, tdz, nlz, dcz);
            } else {
                STEP(tmx, tdx, nlx, dcx);
            }
        }
    }
done:
    return ray_finish(d, t, cell, nlx, nly, nlz, acc_pp, acc_hh);
}

/* The walk of _walk_py, a block of rays at a time: their set-up (block_knots, block_points,
 * block_start), then their counts and voxel steps one ray after the other; ``sse41`` a
 * constant of each build below. */
static inline __attribute__((always_inline)) void walk_body(const walk_args *a, int64_t out[4],
                                                            int sse41)
{
    const grid g = grid_of(a);
    const grid_f64 gf = {
        (double)g.lx, (double)g.ly, (double)g.lz, (double)(g.lx + g.nx), (double)(g.ly + g.ny),
        (double)(g.lz + g.nz), (double)g.nx, (double)g.ny, (double)g.nz,
    };
    const int64_t stride[3] = {g.syz, g.nz, 1};
    int64_t cnt[4] = {0, 0, 0, 0};
    ray_block b;
    ray_dda d;
    for (int64_t r0 = 0; r0 < a->n; r0 += BLOCK) {
        const int m = a->n - r0 < BLOCK ? (int)(a->n - r0) : BLOCK;
        block_knots(a, r0, m, &b, sse41);
        block_points(a, r0, m, &b);
        block_start(a, &g, &gf, r0, m, &b, sse41);
        for (int j = 0; j < m; j++) {
            const int64_t flags = b.flags[j];
            const int kept = flags & RAY_KEPT, hr = a->hit[r0 + j] != 0;
            cnt[1] += (flags & RAY_CUT) != 0;
            cnt[2] += !kept;
            cnt[3] += kept & hr;
            if (!(flags & RAY_WALKED)) {
                continue;
            }
            for (int k = 0; k < 3; k++) {
                d.tm[k] = b.tm[k][j];
                d.td[k] = b.td[k][j];
                d.nl[k] = (int64_t)b.nl[k][j];
                d.dc[k] = flags & (RAY_PX << k) ? stride[k] : -stride[k];
            }
            d.nl0 = d.nl[0] + d.nl[1] + d.nl[2];
            d.cell = (int64_t)b.cell[j];
            d.end_cell = (int64_t)b.end_cell[j];
            d.t1 = b.t1[j];
            d.length = b.length[j];
            d.hit = hr && !(flags & RAY_CLIPPED);
            cnt[0] += walk_one(&d, 0.0, a->acc_pp, a->acc_hh);
        }
    }
    memcpy(out, cnt, sizeof cnt);
}

static void walk_baseline(const walk_args *a, int64_t out[4])
{
    walk_body(a, out, 0);
}

#if defined(__x86_64__) && defined(__GNUC__)
#define HAVE_AVX2_BUILD 1
/* the same walk for AVX2 machines (SSE4.1's rounding for the floors, VEX encoding); no FMA
 * (not in the target, and -ffp-contract=off), so the same bits */
__attribute__((target("avx2"))) static void walk_avx2(const walk_args *a, int64_t out[4])
{
    walk_body(a, out, 1);
}
#endif

static void walk_scalar(const walk_args *a, int64_t out[4])
{
#ifdef HAVE_AVX2_BUILD
    if (__builtin_cpu_supports("avx2")) {
        walk_avx2(a, out);
        return;
    }
#endif
    walk_baseline(a, out);
}

/* ------------------------------------------------------------------ arguments */

/* ``fmt`` is the buffer's format for one item of ``code`` (native byte order) */
static int format_is(const char *fmt, char code)
{
    if (fmt == NULL) {
        return code == 'B';
    }
    if (fmt[0] == '@' || fmt[0] == '=') {
        fmt++;
    }
#if PY_LITTLE_ENDIAN
    else if (fmt[0] == '<') {
        fmt++;
    }
#endif
    if (code == 'q') { /* int64: numpy says 'l' where long is 64 bits */
        return (fmt[0] == 'q' || (fmt[0] == 'l' && sizeof(long) == 8)) && fmt[1] == '\0';
    }
    return fmt[0] == code && fmt[1] == '\0';
}

/* Get ``obj``'s buffer as ``ndim`` dimensions of ``code`` items, the last of them ``cols``
 * long when ``cols`` > 0; C-contiguous unless ``strided``. 0 on success, -1 with an error set
 * (the view is then released). */
static int get_view(PyObject *obj, Py_buffer *view, const char *name, char code, Py_ssize_t size,
                    int ndim, Py_ssize_t cols, int strided, int writable)
{
    int flags = PyBUF_STRIDES | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        return -1;
    }
    if (view->ndim != ndim || view->itemsize != size || !format_is(view->format, code)
        || (cols > 0 && view->shape[ndim - 1] != cols)
        || (!strided && !PyBuffer_IsContiguous(view, 'C'))) {
        PyErr_Format(PyExc_TypeError,
                     "%s: expected a %s%d-D array of '%c' (%zd-byte items)%s, got %d-D '%s'",
                     name, strided ? "" : "contiguous ", ndim, code, size,
                     cols > 0 ? " with 3 columns" : "", view->ndim,
                     view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(walk_doc,
"walk(time_s, k0, kdt, kb, end, hit, below_m, above_m, reach_m, voxel_m, lim_m, lo, shape,\n"
"     acc_pp, acc_hh) -> (steps, cut, skipped, hits)\n\n"
"The DDA walk of orchardmap.rays._walk_py (same arguments and sums, to the bit, for the\n"
"arguments it accepts).\n"
"time_s (N,) float64, kb (K, 3) float64, hit (N,) bool, lo and shape (3,) int64 and\n"
"acc_pp, acc_hh (2 * prod(shape),) float32 are contiguous; end (N, 3) float64 in any\n"
"strides. Adds to acc_pp and acc_hh in place.\n\n"
"Limits _walk_py does not have: at least one knot, every axis of lo within +-2**50 cells\n"
"and shape 1 .. 2**40 cells per axis and in all, else ValueError (numba's walk walks any\n"
"lo and shape). RaySums never passes one: RaySums._place clamps lo and lo + shape to\n"
"+-2**20 cells. The processor picks the build (AVX2 where it has it); walk_baseline is\n"
"the other one.");

/* the arguments of ``walk`` read and checked, then walked by ``body`` without the GIL */
static PyObject *walk_with(PyObject *args, void (*body)(const walk_args *, int64_t[4]))
{
    PyObject *o_time, *o_kb, *o_end, *o_hit, *o_lo, *o_shape, *o_pp, *o_hh;
    walk_args w;
    if (!PyArg_ParseTuple(args, "OddOOOdddddOOOO:walk", &o_time, &w.k0, &w.kdt, &o_kb, &o_end,
                          &o_hit, &w.below_m, &w.above_m, &w.reach_m, &w.voxel_m, &w.lim_m,
                          &o_lo, &o_shape, &o_pp, &o_hh)) {
        return NULL;
    }
    Py_buffer v[8];
    int got = 0;
    PyObject *res = NULL;
#define GET(OBJ, NAME, CODE, SIZE, NDIM, COLS, STRIDED, WRITABLE)                           \
    if (get_view(OBJ, &v[got], NAME, CODE, SIZE, NDIM, COLS, STRIDED, WRITABLE) < 0) {     \
        goto release;                                                                     \
    }                                                                                     \
    got++;
    GET(o_time, "time_s", 'd', 8, 1, 0, 0, 0)
    GET(o_kb, "kb", 'd', 8, 2, 3, 0, 0)
    GET(o_end, "end", 'd', 8, 2, 3, 1, 0)
    GET(o_hit, "hit", '?', 1, 1, 0, 0, 0)
    GET(o_lo, "lo", 'q', 8, 1, 3, 0, 0)
    GET(o_shape, "shape", 'q', 8, 1, 3, 0, 0)
    GET(o_pp, "acc_pp", 'f', 4, 1, 0, 0, 1)
    GET(o_hh, "acc_hh", 'f', 4, 1, 0, 0, 1)
#undef GET
    w.time_s = v[0].buf;
    w.kb = v[1].buf;
    w.nk = v[1].shape[0];
    w.end = v[2].buf;
    w.n = v[2].shape[0];
    w.es0 = v[2].strides[0];
    w.es1 = v[2].strides[1];
    w.hit = v[3].buf;
    memcpy(w.lo, v[4].buf, sizeof w.lo);
    memcpy(w.shape, v[5].buf, sizeof w.shape);
    w.acc_pp = v[6].buf;
    w.acc_hh = v[7].buf;
    if (v[0].shape[0] != w.n || v[3].shape[0] != w.n) {
        PyErr_Format(PyExc_ValueError, "%zd times and %zd hit flags for %zd rays",
                     v[0].shape[0], v[3].shape[0], (Py_ssize_t)w.n);
        goto release;
    }
    if (w.nk < 1) {
        PyErr_SetString(PyExc_ValueError, "kb: no knots");
        goto release;
    }
    for (int i = 0; i < 3; i++) {
        if (w.lo[i] < -((int64_t)1 << 50) || w.lo[i] > ((int64_t)1 << 50)) {
            PyErr_SetString(PyExc_ValueError, "lo: every axis must be within +-2**50 cells");
            goto release;
        }
    }
    /* the cells: 2 floats each, every one of them inside both accumulators */
    uint64_t cells = 1;
    for (int i = 0; i < 3; i++) {
        if (w.shape[i] < 1 || (uint64_t)w.shape[i] > ((uint64_t)1 << 40) / cells) {
            PyErr_SetString(PyExc_ValueError, "shape: every axis must be 1 .. 2**40 cells");
            goto release;
        }
        cells *= (uint64_t)w.shape[i];
    }
    if ((uint64_t)v[6].shape[0] < 2 * cells || (uint64_t)v[7].shape[0] < 2 * cells) {
        PyErr_Format(PyExc_ValueError, "acc_pp, acc_hh: %zd and %zd floats for %llu cells",
                     v[6].shape[0], v[7].shape[0], (unsigned long long)cells);
        goto release;
    }
    int64_t out[4];
    Py_BEGIN_ALLOW_THREADS
    body(&w, out);
    Py_END_ALLOW_THREADS
    res = Py_BuildValue("(LLLL)", (long long)out[0], (long long)out[1], (long long)out[2],
                        (long long)out[3]);
release:
    for (int i = 0; i < got; i++) {
        PyBuffer_Release(&v[i]);
    }
    return res;
}

static PyObject *walk(PyObject *self, PyObject *args)
{
    (void)self;
    return walk_with(args, walk_scalar);
}

PyDoc_STRVAR(walk_baseline_doc,
"walk_baseline(time_s, k0, kdt, kb, end, hit, below_m, above_m, reach_m, voxel_m, lim_m, lo,\n"
"              shape, acc_pp, acc_hh) -> (steps, cut, skipped, hits)\n\n"
"walk, always by its baseline build (the one a machine without AVX2 runs; walk picks the\n"
"AVX2 build where the processor has it). The same arguments, checks and sums, to the bit;\n"
"for tests, so that both builds are compared on any machine.");

static PyObject *walk_baseline_py(PyObject *self, PyObject *args)
{
    (void)self;
    return walk_with(args, walk_baseline);
}

static PyMethodDef methods[] = {
    {"walk", walk, METH_VARARGS, walk_doc},
    {"walk_baseline", walk_baseline_py, METH_VARARGS, walk_baseline_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "orchardmap._walk",
    "The ray walk through the voxels (orchardmap.rays._walk_py in C), built at install.", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__walk(void)
{
    PyObject *m = PyModule_Create(&module);
    /* the rays set up together (tests/test_rays.py walks batches around this length) */
    if (m != NULL && PyModule_AddIntConstant(m, "BLOCK", BLOCK) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
