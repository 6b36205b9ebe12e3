/*
 * Compiled merge loop of segxfer.hierarchical.agglomerate (Eqs. 2-4).
 *
 * The same algorithm as the pure-Python reference, _merge_loop_python in
 * hierarchical.py, step for step: a neighbour map per cluster (here an
 * open-addressing hash table), the smaller map folded into the larger, and a
 * binary min-heap of (-saving, i, j, version_i, version_j) entries ordered like
 * Python tuples, stale entries skipped by version. Every saving is computed with
 * the reference's expression in the same operation order, so the merges, their
 * order and the savings are bit for bit the reference's.
 *
 * Built against the stable ABI (Python >= 3.11, Py_buffer only, no numpy headers).
 * The build is optional (setup.py): without a compiler the package installs and
 * hierarchical.py uses the reference.
 */
#define Py_LIMITED_API 0x030B0000
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define EMPTY (-1)
#define TOMBSTONE (-2)

typedef struct {
    int64_t key; /* node id, EMPTY or TOMBSTONE */
    double val;
} slot;

typedef struct {
    slot *slots;
    int64_t cap;  /* power of two, or 0 */
    int64_t size; /* live entries */
    int64_t used; /* live entries + tombstones */
    int owned;    /* slots malloc'd here (else part of the initial pool) */
} nmap;

static inline uint64_t slot_of(int64_t key, int64_t cap) {
    return ((uint64_t)key * 0x9E3779B97F4A7C15ULL) >> 17 & (uint64_t)(cap - 1);
}

/* Smallest table that holds `size` entries at a load of at most one half. */
static inline int64_t cap_for(int64_t size) {
    int64_t cap = 4;
    while (2 * (size + 1) > cap) cap *= 2;
    return cap;
}

static int nmap_rehash(nmap *m, int64_t cap) {
    slot *slots = malloc((size_t)cap * sizeof(slot));
    if (!slots) return -1;
    for (int64_t s = 0; s < cap; s++) slots[s].key = EMPTY;
    for (int64_t s = 0; s < m->cap; s++) {
        int64_t k = m->slots[s].key;
        if (k < 0) continue;
        uint64_t p = slot_of(k, cap);
        while (slots[p].key != EMPTY) p = (p + 1) & (uint64_t)(cap - 1);
        slots[p] = m->slots[s];
    }
    if (m->owned) free(m->slots);
    m->slots = slots;
    m->owned = 1;
    m->cap = cap;
    m->used = m->size;
    return 0;
}

/* Slot holding key, or -1. */
static inline int64_t nmap_find(const nmap *m, int64_t key) {
    if (m->cap == 0) return -1;
    uint64_t p = slot_of(key, m->cap);
    for (;;) {
        int64_t k = m->slots[p].key;
        if (k == key) return (int64_t)p;
        if (k == EMPTY) return -1;
        p = (p + 1) & (uint64_t)(m->cap - 1);
    }
}

/* m[key] = value (insert or overwrite). */
static int nmap_set(nmap *m, int64_t key, double value) {
    int64_t s = nmap_find(m, key);
    if (s >= 0) {
        m->slots[s].val = value;
        return 0;
    }
    if (2 * (m->used + 1) > m->cap) {
        if (nmap_rehash(m, cap_for(m->size + 1)) < 0) return -1;
    }
    uint64_t p = slot_of(key, m->cap);
    while (m->slots[p].key >= 0) p = (p + 1) & (uint64_t)(m->cap - 1);
    if (m->slots[p].key == EMPTY) m->used++;
    m->slots[p].key = key;
    m->slots[p].val = value;
    m->size++;
    return 0;
}

/* Remove key (present); returns its value. */
static inline double nmap_pop(nmap *m, int64_t key) {
    int64_t s = nmap_find(m, key);
    m->slots[s].key = TOMBSTONE;
    m->size--;
    return m->slots[s].val;
}

static void nmap_free(nmap *m) {
    if (m->owned) free(m->slots);
    m->slots = NULL;
    m->owned = 0;
    m->cap = m->size = m->used = 0;
}

/* 24 bytes (the heap's memory traffic is most of the run): node ids and versions
 * fit in 32 bits because py_merge_loop refuses n >= 2**31. */
typedef struct {
    double neg; /* -saving */
    int32_t i, j, vi, vj;
} entry;

/* Python tuple order: the first differing field decides (-0.0 == 0.0). */
static inline int entry_less(const entry *a, const entry *b) {
    if (a->neg != b->neg) return a->neg < b->neg;
    if (a->i != b->i) return a->i < b->i;
    if (a->j != b->j) return a->j < b->j;
    if (a->vi != b->vi) return a->vi < b->vi;
    return a->vj < b->vj;
}

typedef struct {
    entry *data;
    int64_t size, cap;
} heap;

static void sift_down(heap *h, int64_t pos) {
    entry item = h->data[pos];
    for (;;) {
        int64_t child = 2 * pos + 1;
        if (child >= h->size) break;
        if (child + 1 < h->size && entry_less(&h->data[child + 1], &h->data[child])) child++;
        if (!entry_less(&h->data[child], &item)) break;
        h->data[pos] = h->data[child];
        pos = child;
    }
    h->data[pos] = item;
}

static int heap_push(heap *h, entry e) {
    if (h->size == h->cap) {
        int64_t cap = h->cap ? 2 * h->cap : 1024;
        entry *data = realloc(h->data, (size_t)cap * sizeof(entry));
        if (!data) return -1;
        h->data = data;
        h->cap = cap;
    }
    int64_t pos = h->size++;
    while (pos > 0) {
        int64_t up = (pos - 1) / 2;
        if (!entry_less(&e, &h->data[up])) break;
        h->data[pos] = h->data[up];
        pos = up;
    }
    h->data[pos] = e;
    return 0;
}

static entry heap_pop(heap *h) {
    entry top = h->data[0];
    h->data[0] = h->data[--h->size];
    if (h->size > 0) sift_down(h, 0);
    return top;
}

/* The reference's Eq. 4 expression, same operation order. */
static inline double saving_of(double ci, double ai, double ct, double at, double w) {
    return ci / ai + ct / at - (ci + ct - 2.0 * w) / (ai + at);
}

enum { LOOP_OK = 0, LOOP_NOMEM = -1, LOOP_NONFINITE = -2 };

/* The merge loop; returns the number of merges, or LOOP_NOMEM / LOOP_NONFINITE. */
static int64_t merge_loop(int64_t n, double *area, double *cost, const int64_t *pairs, int64_t e,
                          const double *shared, int64_t n_segments, int64_t *parent,
                          int64_t *merges, double *savings) {
    int64_t status = LOOP_OK, n_merges = 0;
    nmap *nbr = calloc((size_t)(n > 0 ? n : 1), sizeof(nmap));
    int64_t *version = calloc((size_t)(n > 0 ? n : 1), sizeof(int64_t));
    char *alive = malloc((size_t)(n > 0 ? n : 1));
    heap h = {NULL, 0, 0};
    slot *pool = NULL;
    if (!nbr || !version || !alive) {
        status = LOOP_NOMEM;
        goto done;
    }
    memset(alive, 1, (size_t)n);
    /* Initial tables from one pool, each sized for its node's degree. */
    int64_t total_cap = 0;
    for (int64_t k = 0; k < e; k++) {
        if (pairs[2 * k] == pairs[2 * k + 1]) continue;
        version[pairs[2 * k]]++; /* degree count, reset below */
        version[pairs[2 * k + 1]]++;
    }
    for (int64_t i = 0; i < n; i++) total_cap += cap_for(version[i]);
    pool = malloc((size_t)(total_cap > 0 ? total_cap : 1) * sizeof(slot));
    if (!pool) goto nomem;
    for (int64_t i = 0, off = 0; i < n; i++) {
        nbr[i].slots = pool + off;
        nbr[i].cap = cap_for(version[i]);
        for (int64_t s = 0; s < nbr[i].cap; s++) nbr[i].slots[s].key = EMPTY;
        off += nbr[i].cap;
        version[i] = 0;
    }
    for (int64_t k = 0; k < e; k++) {
        int64_t i = pairs[2 * k], j = pairs[2 * k + 1];
        double w = shared[k];
        if (i == j) continue;
        int64_t s = nmap_find(&nbr[i], j);
        if (nmap_set(&nbr[i], j, (s >= 0 ? nbr[i].slots[s].val : 0.0) + w) < 0) goto nomem;
        s = nmap_find(&nbr[j], i);
        if (nmap_set(&nbr[j], i, (s >= 0 ? nbr[j].slots[s].val : 0.0) + w) < 0) goto nomem;
    }
    for (int64_t i = 0; i < n; i++) {
        double ci = cost[i], ai = area[i];
        for (int64_t s = 0; s < nbr[i].cap; s++) {
            int64_t j = nbr[i].slots[s].key;
            if (j <= i) continue; /* also skips EMPTY and TOMBSTONE */
            double saving = saving_of(ci, ai, cost[j], area[j], nbr[i].slots[s].val);
            if (!isfinite(saving)) {
                status = LOOP_NONFINITE;
                goto done;
            }
            entry en = {-saving, (int32_t)i, (int32_t)j, 0, 0};
            if (heap_push(&h, en) < 0) goto nomem;
        }
    }
    for (int64_t i = 0; i < n; i++) parent[i] = i;
    int64_t n_clusters = n;
    while (n_clusters > n_segments && h.size > 0) {
        entry top = heap_pop(&h);
        int64_t i = top.i, j = top.j;
        if (!(alive[i] && alive[j]) || version[i] != top.vi || version[j] != top.vj) continue;
        /* Keep the cluster with the larger neighbour map; fold the other into it. */
        if (nbr[i].size < nbr[j].size) {
            int64_t tmp = i;
            i = j;
            j = tmp;
        }
        nmap *ni = &nbr[i], *nj = &nbr[j];
        double c_ij = nmap_pop(ni, j);
        nmap_pop(nj, i);
        for (int64_t s = 0; s < nj->cap; s++) {
            int64_t t = nj->slots[s].key;
            if (t < 0) continue;
            double w = nj->slots[s].val;
            nmap_pop(&nbr[t], j);
            int64_t si = nmap_find(ni, t);
            double total = (si >= 0 ? ni->slots[si].val : 0.0) + w;
            if (nmap_set(ni, t, total) < 0) goto nomem;
            if (nmap_set(&nbr[t], i, total) < 0) goto nomem;
        }
        nmap_free(nj);
        alive[j] = 0;
        cost[i] = cost[i] + cost[j] - 2.0 * c_ij;
        area[i] = area[i] + area[j];
        version[i] += 1;
        parent[j] = i;
        merges[2 * n_merges] = i;
        merges[2 * n_merges + 1] = j;
        savings[n_merges] = -top.neg;
        n_merges++;
        n_clusters--;
        double ci = cost[i], ai = area[i];
        int64_t vi = version[i];
        for (int64_t s = 0; s < ni->cap; s++) {
            int64_t t = ni->slots[s].key;
            if (t < 0) continue;
            double saving = saving_of(ci, ai, cost[t], area[t], ni->slots[s].val);
            if (!isfinite(saving)) {
                status = LOOP_NONFINITE;
                goto done;
            }
            int32_t a = (int32_t)i, b = (int32_t)t, va = (int32_t)vi, vb = (int32_t)version[t];
            entry en = a < b ? (entry){-saving, a, b, va, vb} : (entry){-saving, b, a, vb, va};
            if (heap_push(&h, en) < 0) goto nomem;
        }
    }
    goto done;
nomem:
    status = LOOP_NOMEM;
done:
    if (nbr)
        for (int64_t i = 0; i < n; i++) nmap_free(&nbr[i]);
    free(nbr);
    free(version);
    free(alive);
    free(h.data);
    free(pool);
    return status == LOOP_OK ? n_merges : status;
}

static int check_len(const Py_buffer *b, Py_ssize_t want, const char *name) {
    if (b->len < want) {
        PyErr_Format(PyExc_ValueError, "%s: buffer of %zd bytes, need %zd", name, b->len, want);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(merge_loop_doc,
             "merge_loop(area, cost, pairs, shared, n_segments, parent, merges, savings) -> int\n\n"
             "The Eqs. 2-4 merge loop on C-contiguous buffers: area, cost (n,) float64 (updated\n"
             "in place), pairs (e, 2) int64 with 0 <= id < n, shared (e,) float64; writes\n"
             "parent (n,) int64, merges (n - 1, 2) int64 and savings (n - 1,) float64 and\n"
             "returns the number of merges, or -2 if a saving was not finite (nothing\n"
             "usable was written).");

static PyObject *py_merge_loop(PyObject *self, PyObject *args) {
    Py_buffer area, cost, pairs, shared, parent, merges, savings;
    Py_ssize_t n_segments;
    (void)self;
    if (!PyArg_ParseTuple(args, "w*w*y*y*nw*w*w*", &area, &cost, &pairs, &shared, &n_segments,
                          &parent, &merges, &savings))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = area.len / 8, e = pairs.len / 16;
    Py_ssize_t m = n > 0 ? n - 1 : 0;
    if (n >= INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "area: 2**31 - 1 nodes or more");
        goto out;
    }
    if (check_len(&cost, 8 * n, "cost") || check_len(&shared, 8 * e, "shared") ||
        check_len(&parent, 8 * n, "parent") || check_len(&merges, 16 * m, "merges") ||
        check_len(&savings, 8 * m, "savings"))
        goto out;
    const int64_t *p = (const int64_t *)pairs.buf;
    for (Py_ssize_t k = 0; k < 2 * e; k++) {
        if (p[k] < 0 || p[k] >= n) {
            PyErr_Format(PyExc_ValueError, "pairs: node id %lld outside 0..%zd", (long long)p[k],
                         n - 1);
            goto out;
        }
    }
    int64_t status;
    Py_BEGIN_ALLOW_THREADS;
    status = merge_loop(n, (double *)area.buf, (double *)cost.buf, p, e,
                        (const double *)shared.buf, n_segments, (int64_t *)parent.buf,
                        (int64_t *)merges.buf, (double *)savings.buf);
    Py_END_ALLOW_THREADS;
    if (status == LOOP_NOMEM) {
        PyErr_NoMemory();
        goto out;
    }
    result = PyLong_FromLongLong(status);
out:
    PyBuffer_Release(&area);
    PyBuffer_Release(&cost);
    PyBuffer_Release(&pairs);
    PyBuffer_Release(&shared);
    PyBuffer_Release(&parent);
    PyBuffer_Release(&merges);
    PyBuffer_Release(&savings);
    return result;
}

static PyMethodDef methods[] = {
    {"merge_loop", py_merge_loop, METH_VARARGS, merge_loop_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_agglomerate", "Compiled Eqs. 2-4 merge loop (see hierarchical.py).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__agglomerate(void) { return PyModule_Create(&module); }
