/* coopcl controller kernel: the per-step arithmetic of controller_fmu/core.py in C.
 *
 * core.CLController.step calls step() once per communication step when the agents'
 * state is kept on flat lists of Python floats (core.py, "the flat lists"). It does,
 * on those same lists and in the same order of operations, what the Python code does:
 *
 *   - the control law (12), the outputs, the window-integral samples and running
 *     sums (13, 16 corrected, 23) and Phi_i (15)            (CLController._agents_scalar)
 *   - the payload part of the outputs, the ring of cumulative rows, and the screens
 *     of _candidate: when they show that offering the window [t - tau, t] to the
 *     history stacks would change nothing (the usual case), nothing is called;
 *     otherwise CLController._candidate runs, in Python, exactly as without the kernel
 *   - the Gamma_i^-1 and theta_hat_i updates (14, 19, 20)   (_update_agents_scalar)
 *
 * and returns sum_i xi_i for the payload update, which stays in Python. No state
 * lives here: every value is read from and written to the controller's attributes,
 * so get_state/set_state, the Python code and this file are interchangeable at any
 * step.
 *
 * Same bits: every expression below is the Python one with the same association
 * (a + b + c is (a + b) + c in both languages), in IEEE double precision, and must
 * be compiled without contraction into fused multiply-adds and without fast-math
 * (-ffp-contract=off -fno-fast-math; controller_fmu/build.py, pyproject.toml).
 * sqrt is correctly rounded in both. tests/test_kernel.py runs both on the same
 * inputs and compares bytes.
 *
 * The module name comes from COOPCL_KERNEL_NAME (the FMU bundles its own copy under
 * a name with its digest); ABI must equal core._KERNEL_ABI or core ignores the module.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#ifndef COOPCL_KERNEL_NAME
#define COOPCL_KERNEL_NAME _kernel
#endif
#define STR_(x) #x
#define STR(x) STR_(x)
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

#define KERNEL_ABI 3

/* The attributes of CLController read here, interned once. */
enum {
    A_TH, A_GI, A_PHI, A_PREV_RECT, A_PREV_FM, A_PREV_YM, A_PREV_FSUM, A_CUM, A_RING, A_OUT_ARR, A_LAM_OUT,
    A_NEGK, A_INV_M, A_NEG_INV_M, A_MG, A_GRAV_L, A_GI_RATE, A_KH_GR, A_KH_GG, A_AGENTS_FILLING, A_J_STAR,
    A_MIN_G2, A_STACK_CHANGED_AT, A_STACK_COUNT_C, A_STACK_CHANGED_AT_C, A_V_MIN_C, A_MIN_Q_C, A_LAMBDA_MAX_C,
    A_CHANGE_ARMED, A_CONSISTENT_SINCE, A_MISMATCH_SINCE, A_K, A_KCONST, A_CANDIDATE, A_CL_ACTIVE, A_GAMMA_INV_C, A_GIC_LOWER, A_GIC_RATE,
    A_GIC_LOWER_RATE, A_KH_GCPC, A_KH_GCGC, N_ATTR
};
static const char* attr_names[N_ATTR] = {
    "_th", "_gi", "_phi", "_prev_rect", "_prev_fm", "_prev_ym", "_prev_fsum", "_cum", "_ring", "_out_arr",
    "_lam_out", "_negK", "_inv_m", "_neg_inv_m", "_mg", "_grav_l", "_gi_rate", "_kh_GR", "_kh_GG",
    "_agents_filling", "_j_star", "_min_g2", "stack_changed_at", "stack_count_c", "stack_changed_at_c",
    "_v_min_c", "_min_q_c", "lambda_max_c", "change_armed", "_consistent_since", "_mismatch_since", "_k",
    "_kconst", "_candidate", "cl_active", "gamma_inv_c", "_gic_lower", "_gic_rate", "_gic_lower_rate",
    "_kh_GcPc", "_kh_GcGc",
};
static PyObject* attr[N_ATTR];

/* _kconst: the constants fixed by the config and the step size (CLController._start). */
enum {
    K_N, K_D, K_LI, K_NWIN, K_M, K_TRAPEZOID, K_H, K_E_AGENT, K_FLOOR, K_HMU_AGENT, K_DUE, K_CHANGE_REL,
    K_CHANGE_ABS, K_CHANGE_WINDOW, K_CHANGE_ARM, K_EPS, K_E_PAYLOAD, K_HMU_PAYLOAD, K_G, N_KCONST
};

/* A float of a list (the lists hold Python floats; anything else is converted). */
static inline double getd(PyObject* list, Py_ssize_t i) {
    PyObject* x = PyList_GET_ITEM(list, i);
    return PyFloat_CheckExact(x) ? PyFloat_AS_DOUBLE(x) : PyFloat_AsDouble(x);
}

/* list[i] = v. A float that only this list holds is overwritten in place: nothing else can see it,
 * and it saves an allocation per entry and step. */
static inline int setd(PyObject* list, Py_ssize_t i, double v) {
    PyObject* old = PyList_GET_ITEM(list, i);
    if (Py_REFCNT(old) == 1 && PyFloat_CheckExact(old)) {
        ((PyFloatObject*)old)->ob_fval = v;
        return 0;
    }
    PyObject* f = PyFloat_FromDouble(v);
    if (f == NULL) return -1;
    PyList_SET_ITEM(list, i, f);
    Py_DECREF(old);
    return 0;
}

/* A list attribute of at least len entries (a new reference), or NULL with an exception set. */
static PyObject* get_list(PyObject* self, int a, Py_ssize_t len) {
    PyObject* x = PyObject_GetAttr(self, attr[a]);
    if (x == NULL) return NULL;
    if (!PyList_CheckExact(x) || PyList_GET_SIZE(x) < len) {
        PyErr_Format(PyExc_TypeError, "kernel: %s must be a list of at least %zd entries", attr_names[a], len);
        Py_DECREF(x);
        return NULL;
    }
    return x;
}

static int get_double(PyObject* self, int a, double* out) {
    PyObject* x = PyObject_GetAttr(self, attr[a]);
    if (x == NULL) return -1;
    *out = PyFloat_AsDouble(x);
    Py_DECREF(x);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* A float attribute that may be None: 1 and the value, 0 for None, -1 on error. */
static int get_optional(PyObject* self, int a, double* out) {
    PyObject* x = PyObject_GetAttr(self, attr[a]);
    if (x == NULL) return -1;
    int has = x != Py_None;
    if (has) {
        *out = PyFloat_AsDouble(x);
        if (*out == -1.0 && PyErr_Occurred()) has = -1;
    }
    Py_DECREF(x);
    return has;
}

static int get_bool(PyObject* self, int a) {
    PyObject* x = PyObject_GetAttr(self, attr[a]);
    if (x == NULL) return -1;
    int r = PyObject_IsTrue(x);
    Py_DECREF(x);
    return r;
}

static int get_buffer(PyObject* obj, Py_buffer* view, Py_ssize_t len, int writable, const char* what) {
    if (PyObject_GetBuffer(obj, view, writable ? PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE
                                               : PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    if (view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0 || view->len < 8 * len) {
        PyErr_Format(PyExc_TypeError, "kernel: %s must be contiguous float64 with at least %zd entries", what, len);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

#define MAX_D 3

/* 1 when offering the window [t - tau, t] (cum - old) may change a history stack or the change
 * detector (then CLController._candidate runs), 0 when it certainly changes nothing: the screens of
 * _candidate and _detect_change, evaluated exactly as there. -1 on error. */
static int needs_candidate(PyObject* self, const double* K, double t, PyObject* cum, PyObject* old,
                           const double* thc, const double* grav, Py_ssize_t n, Py_ssize_t d, int cl_old) {
    const Py_ssize_t nd = n * d, row_len = 3 * nd + 2 * d + 1;
    const double due = K[K_DUE];
    int filling = get_bool(self, A_AGENTS_FILLING);
    if (filling) return filling;  /* 1, or -1 */
    /* Agents: replacing a point can raise lambda_min only if the candidate's G_{j*}^2 exceeds the
     * smallest stored one, once the dwell time has passed. */
    {
        PyObject *js = get_list(self, A_J_STAR, n), *mg2 = get_list(self, A_MIN_G2, n);
        PyObject* ch = PyObject_GetAttr(self, attr[A_STACK_CHANGED_AT]);
        Py_buffer chb;
        int rc = (js && mg2 && ch) ? get_buffer(ch, &chb, n, 0, "stack_changed_at") : -1;
        if (rc == 0) {
            const double* changed_at = (const double*)chb.buf;
            for (Py_ssize_t i = 0; i < n && rc == 0; i++) {
                Py_ssize_t js_i = PyLong_AsSsize_t(PyList_GET_ITEM(js, i));
                if (js_i == -1 && PyErr_Occurred()) {
                    rc = -1;
                    break;
                }
                const Py_ssize_t e = nd + i * d + js_i;
                const double g = getd(cum, e) - getd(old, e);
                if (g * g > getd(mg2, i) * (1.0 - 1e-12) && t - changed_at[i] >= due) rc = 1;
            }
            PyBuffer_Release(&chb);
        }
        Py_XDECREF(js);
        Py_XDECREF(mg2);
        Py_XDECREF(ch);
        if (rc != 0) return rc;
    }
    /* The window's P_c, a = dv_c + g tau e3 and |P_c - G_c^T theta_hat_c|^2 (one pass, as _candidate). */
    const Py_ssize_t o_pc = 2 * nd, o_dv = 3 * nd + d;
    const double tau_w = getd(cum, row_len - 1) - getd(old, row_len - 1);
    double a[MAX_D], r2 = 0.0, p2 = 0.0;
    {
        const double mass = thc[d];
        for (Py_ssize_t j = 0; j < d; j++) {
            const double pc = getd(cum, o_pc + j) - getd(old, o_pc + j);
            const double aj = (getd(cum, o_dv + j) - getd(old, o_dv + j)) + tau_w * grav[j];
            const double r = pc - tau_w * thc[j] - mass * aj;
            r2 += r * r;
            p2 += pc * pc;
            a[j] = aj;
        }
    }
    /* _detect_change changes nothing when: armed and the mismatch is within the threshold with no
     * mismatch stretch open; not armed, consistent, inside a stretch that has not yet lasted
     * change_arm_time; not armed, inconsistent, with no stretch open. */
    if (K[K_CHANGE_REL] > 0 && cl_old) {
        const double mismatch = sqrt(r2) / tau_w;
        const double threshold = K[K_CHANGE_REL] * sqrt(p2) / tau_w + K[K_CHANGE_ABS];
        const double eps = K[K_EPS];
        int armed = get_bool(self, A_CHANGE_ARMED);
        if (armed < 0) return -1;
        double since;
        if (!armed) {
            int has = get_optional(self, A_CONSISTENT_SINCE, &since);
            if (has < 0) return -1;
            if (mismatch < 0.5 * threshold) {
                if (!has || t - since >= K[K_CHANGE_ARM] - eps) return 1;
            } else if (has) {
                return 1;
            }
        } else {
            if (!(mismatch <= threshold)) return 1;
            int has = get_optional(self, A_MISMATCH_SINCE, &since);
            if (has != 0) return has < 0 ? -1 : 1;
        }
    }
    /* Payload: a stack still filling takes the window; a full one only after the dwell time and if
     * the Rayleigh bound allows an improvement. */
    PyObject* x = PyObject_GetAttr(self, attr[A_STACK_COUNT_C]);
    if (x == NULL) return -1;
    const Py_ssize_t count_c = PyLong_AsSsize_t(x);
    Py_DECREF(x);
    if (count_c == -1 && PyErr_Occurred()) return -1;
    if (count_c < (Py_ssize_t)K[K_M]) return 1;
    double changed_at_c, min_q, lam_max;
    if (get_double(self, A_STACK_CHANGED_AT_C, &changed_at_c) < 0) return -1;
    if (!(t - changed_at_c >= due)) return 0;
    if (get_double(self, A_MIN_Q_C, &min_q) < 0 || get_double(self, A_LAMBDA_MAX_C, &lam_max) < 0) return -1;
    PyObject* v = get_list(self, A_V_MIN_C, d + 1);
    if (v == NULL) return -1;
    double q = 0.0;
    const double vd_ = getd(v, d);
    for (Py_ssize_t j = 0; j < d; j++) {
        const double gv = tau_w * getd(v, j) + vd_ * a[j];  /* G_c^T v */
        q += gv * gv;
    }
    Py_DECREF(v);
    return q < min_q - 1e-10 * lam_max ? 0 : 1;
}


/* The payload update (22), (24), (25) over [t, t + h], as CLController._update_payload (element-wise,
 * then the matrix-vector product summed left to right and the Cholesky solve of _cholesky_solve).
 * Writes gamma_inv_c and theta_c_hat in place and sets _gic_lower. Returns 1 when done, 0 when the
 * Python code must do it (nothing changed: the spectrum of Gamma_c^-1 needs a look, or an array is
 * not as expected), -1 on error. */
static int update_payload(PyObject* self, const double* K, const double* xsum, Py_ssize_t n, Py_ssize_t d,
                          int active, PyObject* thc_obj) {
    const Py_ssize_t p = d + 1;
    const double e = K[K_E_PAYLOAD], floor_ = K[K_FLOOR], hmu = K[K_HMU_PAYLOAD];
    double lower, lower_rate = 0.0;
    if (get_double(self, A_GIC_LOWER, &lower) < 0) return -1;
    if (active && get_double(self, A_GIC_LOWER_RATE, &lower_rate) < 0) return -1;
    lower = lower * e;
    if (active) lower += lower_rate;
    if (lower < floor_) return 0;  /* eigh and clipping: Python */

    PyObject *gobj = NULL, *robj = NULL, *pcobj = NULL, *ggobj = NULL;
    Py_buffer gb, tb, rb, pcb, ggb;
    int have_g = 0, have_t = 0, have_r = 0, have_pc = 0, have_gg = 0, rc = 0;
    gobj = PyObject_GetAttr(self, attr[A_GAMMA_INV_C]);
    if (gobj == NULL) return -1;
    if (PyObject_GetBuffer(gobj, &gb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) == 0) have_g = 1;
    if (have_g && PyObject_GetBuffer(thc_obj, &tb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) == 0) have_t = 1;
    int ok = have_g && have_t && gb.itemsize == 8 && strcmp(gb.format, "d") == 0 && gb.len == 8 * p * p &&
             tb.itemsize == 8 && strcmp(tb.format, "d") == 0 && tb.len == 8 * p;
    if (ok && active) {
        robj = PyObject_GetAttr(self, attr[A_GIC_RATE]);
        pcobj = PyObject_GetAttr(self, attr[A_KH_GCPC]);
        ggobj = PyObject_GetAttr(self, attr[A_KH_GCGC]);
        if (robj == NULL || pcobj == NULL || ggobj == NULL) {
            rc = -1;
            goto out;
        }
        if (PyObject_GetBuffer(robj, &rb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) have_r = 1;
        if (PyObject_GetBuffer(pcobj, &pcb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) have_pc = 1;
        if (PyObject_GetBuffer(ggobj, &ggb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) have_gg = 1;
        ok = have_r && have_pc && have_gg && rb.itemsize == 8 && strcmp(rb.format, "d") == 0 &&
             rb.len == 8 * p * p && pcb.itemsize == 8 && strcmp(pcb.format, "d") == 0 && pcb.len == 8 * p &&
             ggb.itemsize == 8 && strcmp(ggb.format, "d") == 0 && ggb.len == 8 * p * p;
    }
    PyErr_Clear();  /* a buffer that could not be had: the Python code does the update */
    if (!ok) goto out;
    {
        double* gic = (double*)gb.buf;
        double* thc = (double*)tb.buf;
        double A[(MAX_D + 1) * (MAX_D + 1)], L[(MAX_D + 1) * (MAX_D + 1)], rhs[MAX_D + 1], y[MAX_D + 1];
        for (Py_ssize_t q = 0; q < p * p; q++) {
            double g = gic[q] * e;
            if (active) g += ((const double*)rb.buf)[q];
            gic[q] = g;
        }
        PyObject* lo = PyFloat_FromDouble(lower);
        if (lo == NULL || PyObject_SetAttr(self, attr[A_GIC_LOWER], lo) < 0) {
            Py_XDECREF(lo);
            rc = -1;
            goto out;
        }
        Py_DECREF(lo);
        /* (22): Phi_c = (1/N) Y_f^T sum_i xi_i, Y_f = [I_d, g e3] */
        const double nf = (double)n;
        double phic[MAX_D + 1];
        for (Py_ssize_t j = 0; j < d; j++) phic[j] = xsum[j] / nf;
        phic[d] = d == 3 ? K[K_G] * xsum[2] / nf : 0.0;
        for (Py_ssize_t i = 0; i < p; i++) {
            double s = 0.0;
            for (Py_ssize_t j = 0; j < p; j++) s += gic[i * p + j] * thc[j];
            rhs[i] = s - hmu * phic[i];
            if (active) rhs[i] = rhs[i] + ((const double*)pcb.buf)[i];
        }
        for (Py_ssize_t q = 0; q < p * p; q++) A[q] = active ? gic[q] + ((const double*)ggb.buf)[q] : gic[q];
        /* Cholesky A = L L^T (lower triangle of A), then L y = rhs, L^T x = y */
        for (Py_ssize_t j = 0; j < p; j++) {
            double s = A[j * p + j];
            for (Py_ssize_t k = 0; k < j; k++) s -= L[j * p + k] * L[j * p + k];
            const double ljj = s >= 0.0 ? sqrt(s) : NAN;
            L[j * p + j] = ljj;
            for (Py_ssize_t i = j + 1; i < p; i++) {
                double s2 = A[i * p + j];
                for (Py_ssize_t k = 0; k < j; k++) s2 -= L[i * p + k] * L[j * p + k];
                L[i * p + j] = s2 / ljj;
            }
        }
        for (Py_ssize_t i = 0; i < p; i++) {
            double s = rhs[i];
            for (Py_ssize_t k = 0; k < i; k++) s -= L[i * p + k] * y[k];
            y[i] = s / L[i * p + i];
        }
        for (Py_ssize_t i = p - 1; i >= 0; i--) {
            double s = y[i];
            for (Py_ssize_t k = i + 1; k < p; k++) s -= L[k * p + i] * thc[k];
            thc[i] = s / L[i * p + i];
        }
        rc = 1;
    }
out:
    if (have_g) PyBuffer_Release(&gb);
    if (have_t) PyBuffer_Release(&tb);
    if (have_r) PyBuffer_Release(&rb);
    if (have_pc) PyBuffer_Release(&pcb);
    if (have_gg) PyBuffer_Release(&ggb);
    Py_XDECREF(gobj);
    Py_XDECREF(robj);
    Py_XDECREF(pcobj);
    Py_XDECREF(ggobj);
    return rc;
}

/* step(ctl, t, u, theta_c_hat, cl_new) -> True when the whole step is done; sum_i xi_i as a list of d
 * floats when the payload update is left to the caller; None when u holds a non-finite value,
 * NotImplemented when u is not n_in contiguous float64 (nothing is changed then). u: the inputs at t, contiguous float64.
 * theta_c_hat: theta_hat_c at t. cl_new: whether the CL terms are on for the update to t + h. */
static PyObject* step(PyObject* module, PyObject* const* args, Py_ssize_t nargs) {
    (void)module;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "kernel.step(ctl, t, u, theta_c_hat, cl_new)");
        return NULL;
    }
    PyObject* self = args[0];
    const double t = PyFloat_AsDouble(args[1]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    const int cl_new = PyObject_IsTrue(args[4]);
    if (cl_new < 0) return NULL;

    PyObject* result = NULL;
    PyObject* o[N_ATTR] = {NULL};
    Py_buffer ub = {0}, thb = {0}, outb = {0};
    int have_u = 0, have_th = 0, have_out = 0;

    PyObject* kc = PyObject_GetAttr(self, attr[A_KCONST]);
    if (kc == NULL) return NULL;
    if (!PyTuple_CheckExact(kc) || PyTuple_GET_SIZE(kc) != N_KCONST) {
        PyErr_SetString(PyExc_TypeError, "kernel: _kconst must be the tuple made by CLController._start");
        Py_DECREF(kc);
        return NULL;
    }
    double K[N_KCONST];
    for (int i = 0; i < N_KCONST; i++) {
        K[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(kc, i));
        if (K[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(kc);
            return NULL;
        }
    }
    Py_DECREF(kc);
    const Py_ssize_t n = (Py_ssize_t)K[K_N], d = (Py_ssize_t)K[K_D], li = (Py_ssize_t)K[K_LI];
    const Py_ssize_t n_win = (Py_ssize_t)K[K_NWIN];
    const Py_ssize_t nd = n * d, n_in = 3 + 9 * n + 3;
    const double h = K[K_H];
    if (d < 1 || d > MAX_D) {
        PyErr_SetString(PyExc_ValueError, "kernel: dimension must be 1 to 3");
        return NULL;
    }

    /* u: exactly n_in contiguous float64, else NotImplemented (the caller converts it and calls again) */
    if (PyObject_GetBuffer(args[2], &ub, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        Py_RETURN_NOTIMPLEMENTED;
    }
    have_u = 1;
    if (ub.ndim != 1 || ub.itemsize != 8 || ub.format == NULL || strcmp(ub.format, "d") != 0 || ub.len != 8 * n_in) {
        result = Py_NotImplemented;
        Py_INCREF(result);
        goto done;
    }
    const double* u = (const double*)ub.buf;
    for (Py_ssize_t i = 0; i < n_in; i++) {
        if (!isfinite(u[i])) {
            result = Py_None;
            Py_INCREF(result);
            goto done;
        }
    }
    if (get_buffer(args[3], &thb, d + 1, 0, "theta_c_hat") < 0) goto done;
    have_th = 1;
    const double* thc = (const double*)thb.buf;

    long kstep;
    {
        PyObject* x = PyObject_GetAttr(self, attr[A_K]);
        if (x == NULL) goto done;
        kstep = PyLong_AsLong(x);
        Py_DECREF(x);
        if (kstep == -1 && PyErr_Occurred()) goto done;
    }

    /* Lists of the per-step state and constants. */
    const Py_ssize_t row_len = 3 * nd + 2 * d + 1;
    struct { int a; Py_ssize_t len; } lists[] = {
        {A_TH, nd}, {A_GI, nd}, {A_PHI, nd}, {A_PREV_RECT, nd}, {A_PREV_FM, nd}, {A_PREV_YM, nd},
        {A_PREV_FSUM, d}, {A_CUM, row_len}, {A_RING, n_win + 1}, {A_LAM_OUT, n + 1}, {A_NEGK, n},
        {A_INV_M, n}, {A_NEG_INV_M, n}, {A_MG, nd}, {A_GRAV_L, d},
    };
    for (size_t q = 0; q < sizeof lists / sizeof lists[0]; q++) {
        o[lists[q].a] = get_list(self, lists[q].a, lists[q].len);
        if (o[lists[q].a] == NULL) goto done;
    }
    o[A_OUT_ARR] = PyObject_GetAttr(self, attr[A_OUT_ARR]);
    if (o[A_OUT_ARR] == NULL) goto done;
    if (get_buffer(o[A_OUT_ARR], &outb, 9 * n + 4 + n + 2, 1, "_out_arr") < 0) goto done;
    have_out = 1;
    double* out = (double*)outb.buf;

    PyObject *th = o[A_TH], *cum = o[A_CUM], *phi = o[A_PHI], *prev_rect = o[A_PREV_RECT];
    PyObject *prev_fm = o[A_PREV_FM], *prev_ym = o[A_PREV_YM], *grav = o[A_GRAV_L];
    PyObject *negK = o[A_NEGK], *inv_m = o[A_INV_M], *neg_inv_m = o[A_NEG_INV_M], *mg = o[A_MG];

    /* (11): f_hat^d = Y_f theta_hat_c / N, Y_f = [I_d, g e3] */
    const double nf = (double)n;
    double fd[MAX_D], g_l[MAX_D], vd[MAX_D], fsum[MAX_D], xsum[MAX_D];
    for (Py_ssize_t j = 0; j < d; j++) {
        fd[j] = thc[j] / nf;
        g_l[j] = getd(grav, j);
        vd[j] = u[j];
        fsum[j] = 0.0;
        xsum[j] = 0.0;
    }
    if (d == 3) fd[2] = (thc[2] + g_l[2] * thc[3]) / nf;

    /* Quadrature weights (w_prev, w_cur, w_rect); no increment at k = 0. */
    double w_prev, w_cur, w_rect;
    if (kstep == 0) {
        w_prev = w_cur = w_rect = 0.0;
    } else if (K[K_TRAPEZOID] != 0.0) {
        w_prev = 0.5 * h, w_cur = 1.0, w_rect = h;
    } else {
        w_prev = h, w_cur = 0.0, w_rect = h;
    }

    /* The agents: control law (12), outputs, samples, window integrals, Phi_i (15). */
    Py_ssize_t e = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double* v = u + 3 + 9 * i + 3;
        const double* f = u + 3 + 9 * i + 6;
        double s2 = 0.0;
        for (Py_ssize_t j = 0; j < d; j++) s2 += v[j] * v[j];
        const double speed = sqrt(s2);
        const double nK = getd(negK, i), im = getd(inv_m, i), nim = getd(neg_inv_m, i);
        Py_ssize_t oo = 9 * i;
        for (Py_ssize_t j = 0; j < d; j++, e++, oo++) {
            const double vj = v[j];
            const double xi = vj - vd[j];  /* xi_i = x_i' - v^d */
            const double yv = speed * vj;  /* Y_i = ||x_i'|| x_i' */
            const double tj = getd(th, e);
            const double F = nK * xi + fd[j] + getd(mg, e) + tj * yv;  /* (12) */
            out[oo] = F;
            out[oo + 3] = tj;
            out[oo + 6] = fd[j];
            const double fj = f[j];
            const double a = fj * nim;
            const double y = yv * im;
            if (setd(cum, e, (getd(cum, e) + (getd(prev_fm, e) + a * w_cur) * w_prev) + w_rect * getd(prev_rect, e)) < 0 ||
                setd(cum, nd + e, getd(cum, nd + e) + (getd(prev_ym, e) + y * w_cur) * w_prev) < 0 ||
                setd(prev_rect, e, F * im - g_l[j]) < 0 || setd(prev_fm, e, a) < 0 || setd(prev_ym, e, y) < 0 ||
                setd(cum, li + e, vj) < 0)
                goto done;
            fsum[j] += fj;
            xsum[j] += xi;
            if (setd(phi, e, speed * xi * vj) < 0) goto done;  /* (15) */
        }
    }
    {
        PyObject* pfs = o[A_PREV_FSUM];
        for (Py_ssize_t j = 0; j < d; j++) {
            if (setd(cum, 2 * nd + j, getd(cum, 2 * nd + j) + (getd(pfs, j) + fsum[j] * w_cur) * w_prev) < 0 ||
                setd(pfs, j, fsum[j]) < 0)
                goto done;
        }
    }
    /* The payload part of the outputs: the estimates at t, the lambda_min of the stacks they came from,
     * the flag they were updated with. */
    const int cl_old = get_bool(self, A_CL_ACTIVE);
    if (cl_old < 0) goto done;
    {
        const Py_ssize_t base = 9 * n;
        for (Py_ssize_t j = 0; j < d; j++) out[base + j] = thc[j];
        out[base + 3] = thc[d];
        PyObject* lam = o[A_LAM_OUT];
        for (Py_ssize_t i = 0; i <= n; i++) out[base + 4 + i] = getd(lam, i);
        out[base + 5 + n] = cl_old ? 1.0 : 0.0;
    }
    {
        const Py_ssize_t vc0 = 3 + 9 * n;
        for (Py_ssize_t j = 0; j < d; j++)
            if (setd(cum, li + nd + j, u[vc0 + j]) < 0) goto done;
        if (setd(cum, row_len - 1, t) < 0) goto done;
    }
    /* ring[k % len(ring)][:] = cum (the same float objects) */
    PyObject* ring = o[A_RING];
    const Py_ssize_t n_ring = PyList_GET_SIZE(ring);
    {
        PyObject* row = PyList_GET_ITEM(ring, kstep % n_ring);
        if (!PyList_CheckExact(row) || PyList_GET_SIZE(row) != row_len) {
            PyErr_SetString(PyExc_TypeError, "kernel: every row of _ring must be a list like _cum");
            goto done;
        }
        for (Py_ssize_t q = 0; q < row_len; q++) {
            PyObject* x = PyList_GET_ITEM(cum, q);
            PyObject* old = PyList_GET_ITEM(row, q);
            Py_INCREF(x);
            PyList_SET_ITEM(row, q, x);
            Py_DECREF(old);
        }
    }
    if (kstep >= n_win) {
        PyObject* old = PyList_GET_ITEM(ring, (kstep - n_win) % n_ring);
        if (!PyList_CheckExact(old) || PyList_GET_SIZE(old) != row_len) {
            PyErr_SetString(PyExc_TypeError, "kernel: every row of _ring must be a list like _cum");
            goto done;
        }
        int rc = needs_candidate(self, K, t, cum, old, thc, g_l, n, d, cl_old);
        if (rc < 0) goto done;
        if (rc) {  /* some stack may change: CLController._candidate decides, as without the kernel */
            PyObject* thc_list = PyList_New(d + 1);
            if (thc_list == NULL) goto done;
            for (Py_ssize_t j = 0; j <= d; j++) {
                PyObject* x = PyFloat_FromDouble(thc[j]);
                if (x == NULL) {
                    Py_DECREF(thc_list);
                    goto done;
                }
                PyList_SET_ITEM(thc_list, j, x);
            }
            PyObject* tt = PyFloat_FromDouble(t);
            PyObject* r = tt ? PyObject_CallMethodObjArgs(self, attr[A_CANDIDATE], tt, cum, old, thc_list, NULL) : NULL;
            Py_XDECREF(tt);
            Py_DECREF(thc_list);
            if (r == NULL) goto done;
            Py_DECREF(r);
        }
    }
    /* (14), (19), (20): Gamma_i^-1 and theta_hat_i over [t, t + h], with the rates as the stacks are now. */
    {
        const double floor_ = K[K_FLOOR], ea = K[K_E_AGENT], hmu = K[K_HMU_AGENT];
        PyObject* gi_l = o[A_GI];
        if (cl_new) {
            PyObject *rate = get_list(self, A_GI_RATE, nd), *khGR = get_list(self, A_KH_GR, nd),
                     *khGG = get_list(self, A_KH_GG, nd);
            int ok = rate && khGR && khGG;
            for (Py_ssize_t q = 0; ok && q < nd; q++) {
                double gi = getd(gi_l, q) * ea + getd(rate, q);
                if (floor_ > gi) gi = floor_;
                ok = setd(gi_l, q, gi) == 0 &&
                     setd(th, q, (gi * getd(th, q) - hmu * getd(phi, q) + getd(khGR, q)) / (gi + getd(khGG, q))) == 0;
            }
            Py_XDECREF(rate);
            Py_XDECREF(khGR);
            Py_XDECREF(khGG);
            if (!ok) goto done;
        } else {
            for (Py_ssize_t q = 0; q < nd; q++) {
                double gi = getd(gi_l, q) * ea;
                if (floor_ > gi) gi = floor_;
                if (setd(gi_l, q, gi) < 0 || setd(th, q, getd(th, q) - hmu * getd(phi, q) / gi) < 0) goto done;
            }
        }
    }
    /* The payload, unless the Python code must do it: then sum_i xi_i goes back for it. The kernel
     * has read theta_c_hat (thb) for the last time above; it is written in place here. */
    PyBuffer_Release(&thb);
    have_th = 0;
    {
        int rc = update_payload(self, K, xsum, n, d, cl_new, args[3]);
        if (rc < 0) goto done;
        if (rc == 1) {
            result = Py_True;
            Py_INCREF(result);
            goto done;
        }
    }
    result = PyList_New(d);
    if (result == NULL) goto done;
    for (Py_ssize_t j = 0; j < d; j++) {
        PyObject* x = PyFloat_FromDouble(xsum[j]);
        if (x == NULL) {
            Py_CLEAR(result);
            goto done;
        }
        PyList_SET_ITEM(result, j, x);
    }

done:
    if (have_u) PyBuffer_Release(&ub);
    if (have_th) PyBuffer_Release(&thb);
    if (have_out) PyBuffer_Release(&outb);
    for (int a = 0; a < N_ATTR; a++) Py_XDECREF(o[a]);
    return result;
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))step, METH_FASTCALL,
     "step(ctl, t, u, theta_c_hat, cl_new): the agents' part of CLController.step; sum_i xi_i, or None "
     "for a non-finite input."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, STR(COOPCL_KERNEL_NAME), "coopcl controller kernel (see kernel.c)", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC CAT(PyInit_, COOPCL_KERNEL_NAME)(void) {
    for (int a = 0; a < N_ATTR; a++) {
        if (attr[a] == NULL) {
            attr[a] = PyUnicode_InternFromString(attr_names[a]);
            if (attr[a] == NULL) return NULL;
        }
    }
    PyObject* m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddIntConstant(m, "ABI", KERNEL_ABI) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
