/* THE COMPILED KERNEL: `World._rk4` (sitl/physics/world.py) in C, the same arithmetic in the same order, so that its
 * results are bit for bit those of the Python kernel (tests/sitl/test_kernel.py checks it step by step). Built by
 * the package where a C compiler is there (setup.py, an optional extension); without it the simulator runs the
 * Python kernel. Compiled without floating-point contraction (-ffp-contract=off): a fused multiply-add rounds
 * once where Python rounds twice, and aarch64 compilers fuse by default.
 *
 * rk4(s, dt_s, first_only, held, body, tip_held, tip_anchor, ground_law, feet_xyz, feet_anchors) -> list
 *   s            the 13 states (list): position NED, velocity NED, quaternion w x y z, body rates FRD
 *   held         World._held (18 items: wind, drag constants, thrust, external and disturbance forces, the held
 *                torque, tip_active, ground_active)
 *   body         World._body_consts (1/m, g, Ixx, Iyy, Izz, Izz-Iyy, Ixx-Izz, Iyy-Ixx, lock)
 *   tip_held     World._tip_held (17 floats) or None when the tip is not active
 *   tip_anchor   the target's stick anchor (3 floats) or None
 *   ground_law   World._ground_law (k, c, kt, ct, mu) or None when the ground is not active
 *   feet_xyz     the four feet in the body frame (12 floats)
 *   feet_anchors the feet's stick anchors (4 items, each None or 2+ floats)
 * Returns the state after one RK4 step (the quaternion renormalised), or with first_only the derivative at s. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

static int get_doubles(PyObject *seq, double *out, Py_ssize_t n, const char *what) {
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) < n) {
        PyErr_Format(PyExc_ValueError, "%s: %zd items expected", what, n);
        Py_DECREF(fast);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(items[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

/* a tuple of `size` items: its first `n` as doubles into out, the rest as truths into flags */
static int get_tuple(PyObject *t, Py_ssize_t size, Py_ssize_t n, double *out, int *flags, const char *what) {
    if (!PyTuple_Check(t) || PyTuple_GET_SIZE(t) != size) {
        PyErr_Format(PyExc_TypeError, "%s must be a tuple of %zd", what, size);
        return -1;
    }
    if (get_doubles(t, out, n, what) < 0) return -1;
    for (Py_ssize_t i = n; i < size; i++) {
        flags[i - n] = PyObject_IsTrue(PyTuple_GET_ITEM(t, i));
        if (flags[i - n] < 0) return -1;
    }
    return 0;
}

static PyObject *list_of(const double *v, int n) {
    PyObject *out = PyList_New(n);
    if (out == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, f);
    }
    return out;
}

/* the moment about the centre of mass, in the body frame, of a force f (NED) at the body point r: r x R^T f,
 * added to t (R's rows r0.., r1.., r2..: body FRD -> NED) */
static inline void add_moment(const double R[9], double fx, double fy, double fz, double rx, double ry, double rz,
                              double t[3]) {
    double bx = R[0] * fx + R[3] * fy + R[6] * fz;
    double by = R[1] * fx + R[4] * fy + R[7] * fz;
    double bz = R[2] * fx + R[5] * fy + R[8] * fz;
    t[0] += ry * bz - rz * by;
    t[1] += rz * bx - rx * bz;
    t[2] += rx * by - ry * bx;
}

static PyObject *rk4(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "rk4 takes 10 arguments");
        return NULL;
    }
    double s[13], hd[16], bc[8], th[17] = {0}, anc[3] = {0}, gl[5] = {0}, fxyz[12] = {0}, fanc[4][2] = {{0}};
    int has_anchor = 0, fa_has[4] = {0, 0, 0, 0};
    if (get_doubles(args[0], s, 13, "rk4: s") < 0) return NULL;
    double dt_s = PyFloat_AsDouble(args[1]);
    if (dt_s == -1.0 && PyErr_Occurred()) return NULL;
    int first_only = PyObject_IsTrue(args[2]);
    if (first_only < 0) return NULL;
    int held_flags[2], lock;
    if (get_tuple(args[3], 18, 16, hd, held_flags, "rk4: held") < 0) return NULL;
    if (get_tuple(args[4], 9, 8, bc, &lock, "rk4: body") < 0) return NULL;
    const int tip_active = held_flags[0], ground_active = held_flags[1];
    if (tip_active) {
        if (get_doubles(args[5], th, 17, "rk4: tip_held") < 0) return NULL;
        if (args[6] != Py_None) {
            if (get_doubles(args[6], anc, 3, "rk4: tip_anchor") < 0) return NULL;
            has_anchor = 1;
        }
    }
    if (ground_active) {
        if (get_doubles(args[7], gl, 5, "rk4: ground_law") < 0) return NULL;
        if (get_doubles(args[8], fxyz, 12, "rk4: feet_xyz") < 0) return NULL;
        PyObject *fast = PySequence_Fast(args[9], "rk4: feet_anchors");
        if (fast == NULL) return NULL;
        if (PySequence_Fast_GET_SIZE(fast) != 4) {
            Py_DECREF(fast);
            PyErr_SetString(PyExc_ValueError, "rk4: feet_anchors must hold 4 items");
            return NULL;
        }
        for (int i = 0; i < 4; i++) {
            PyObject *a = PySequence_Fast_GET_ITEM(fast, i);
            if (a != Py_None) {
                if (get_doubles(a, fanc[i], 2, "rk4: a foot's anchor") < 0) {
                    Py_DECREF(fast);
                    return NULL;
                }
                fa_has[i] = 1;
            }
        }
        Py_DECREF(fast);
    }

    const double wn = hd[0], we = hd[1], wd = hd[2], kdx = hd[3], kdy = hd[4], kdz = hd[5], thrust = hd[6];
    const double efn = hd[7], efe = hd[8], efd = hd[9], dfn = hd[10], dfe = hd[11], dfd = hd[12];
    const double htx = hd[13], hty = hd[14], htz = hd[15];
    const double inv_m = bc[0], g = bc[1], ixx = bc[2], iyy = bc[3], izz = bc[4], cp = bc[5], cq = bc[6], cr = bc[7];
    const double ox = th[0], oy = th[1], oz = th[2], nx = th[3], ny = th[4], nz = th[5], k = th[6], c = th[7];
    const double kt = th[8], ct = th[9], mu = th[10], trx = th[11], try_ = th[12], trz = th[13];
    const double rdx = th[14], rdy = th[15], rdz = th[16];
    const double gk = gl[0], gc = gl[1], gkt = gl[2], gct = gl[3], gmu = gl[4];
    const double nkdx = -kdx, nkdy = -kdy, nkdz = -kdz;
    const double h2 = 0.5 * dt_s;
    double ka[13], kb[13], kc[13], kd[13];
    double x[13]; /* the stage's state: the step's start, then s + h k */
    memcpy(x, s, sizeof x);
    for (int stage = 0; stage < 4; stage++) {
        const double sn = x[0], se = x[1], sd = x[2], vn = x[3], ve = x[4], vd = x[5];
        const double qw = x[6], qx = x[7], qy = x[8], qz = x[9], wp = x[10], wq = x[11], wr = x[12];
        double d6, d7, d8, d9, d10, d11, d12;
        double xx = qx * qx, yy = qy * qy, zz = qz * qz;
        double xy = qx * qy, xz = qx * qz, yz = qy * qz;
        double wx = qw * qx, wy = qw * qy, wz = qw * qz;
        double r00 = 1.0 - 2.0 * (yy + zz);
        double r01 = 2.0 * (xy - wz);
        double r02 = 2.0 * (xz + wy);
        double r10 = 2.0 * (xy + wz);
        double r11 = 1.0 - 2.0 * (xx + zz);
        double r12 = 2.0 * (yz - wx);
        double r20 = 2.0 * (xz - wy);
        double r21 = 2.0 * (yz + wx);
        double r22 = 1.0 - 2.0 * (xx + yy);
        const double R[9] = {r00, r01, r02, r10, r11, r12, r20, r21, r22};
        double an = vn - wn, ae = ve - we, ad = vd - wd;
        double ub = r00 * an + r10 * ae + r20 * ad;
        double vb = r01 * an + r11 * ae + r21 * ad;
        double wb = r02 * an + r12 * ae + r22 * ad;
        double fbx = (ub >= 0.0 ? nkdx * ub : kdx * ub) * ub;
        double fby = (vb >= 0.0 ? nkdy * vb : kdy * vb) * vb;
        double fbz = (wb >= 0.0 ? nkdz * wb : kdz * wb) * wb - thrust;
        double fn_ = r00 * fbx + r01 * fby + r02 * fbz + efn + dfn;
        double fe_ = r10 * fbx + r11 * fby + r12 * fbz + efe + dfe;
        double fd_ = r20 * fbx + r21 * fby + r22 * fbz + efd + dfd;
        double t[3] = {htx, hty, htz};  /* the torque: held part, then each contact's moment */
        if (tip_active) {
            double pn = sn + r00 * trx + r01 * try_ + r02 * trz;
            double pe = se + r10 * trx + r11 * try_ + r12 * trz;
            double pd = sd + r20 * trx + r21 * try_ + r22 * trz;
            double dist = (pn - ox) * nx + (pe - oy) * ny + (pd - oz) * nz;
            if (dist < 0.0) {
                double cx = wq * trz - wr * try_ + rdx;
                double cy = wr * trx - wp * trz + rdy;
                double cz = wp * try_ - wq * trx + rdz;
                double un = vn + r00 * cx + r01 * cy + r02 * cz;
                double ue = ve + r10 * cx + r11 * cy + r12 * cz;
                double ud = vd + r20 * cx + r21 * cy + r22 * cz;
                double u_n = un * nx + ue * ny + ud * nz;
                double f_n = k * -dist - c * u_n;
                if (f_n < 0.0) f_n = 0.0;
                double dx, dy, dz;
                if (!has_anchor) {
                    dx = dy = dz = 0.0;
                } else {
                    dx = pn - anc[0];
                    dy = pe - anc[1];
                    dz = pd - anc[2];
                    double dn = dx * nx + dy * ny + dz * nz;
                    dx = dx - dn * nx;
                    dy = dy - dn * ny;
                    dz = dz - dn * nz;
                }
                double fx = -kt * dx - ct * (un - u_n * nx);
                double fy = -kt * dy - ct * (ue - u_n * ny);
                double fz = -kt * dz - ct * (ud - u_n * nz);
                double trial = sqrt(fx * fx + fy * fy + fz * fz);
                double cap = mu * f_n;
                if (trial > cap) {
                    double sc = trial > 0.0 ? cap / trial : 0.0;
                    fx = fx * sc;
                    fy = fy * sc;
                    fz = fz * sc;
                }
                fx = f_n * nx + fx;
                fy = f_n * ny + fy;
                fz = f_n * nz + fz;
                fn_ += fx;
                fe_ += fy;
                fd_ += fz;
                add_moment(R, fx, fy, fz, trx, try_, trz, t);
            }
        }
        if (ground_active) {
            for (int i = 0; i < 4; i++) {
                double rx = fxyz[3 * i], ry = fxyz[3 * i + 1], rz = fxyz[3 * i + 2];
                double pd = sd + r20 * rx + r21 * ry + r22 * rz;
                if (pd <= 0.0) continue;
                double pn = sn + r00 * rx + r01 * ry + r02 * rz;
                double pe = se + r10 * rx + r11 * ry + r12 * rz;
                double cx = wq * rz - wr * ry;
                double cy = wr * rx - wp * rz;
                double cz = wp * ry - wq * rx;
                double un = vn + r00 * cx + r01 * cy + r02 * cz;
                double ue = ve + r10 * cx + r11 * cy + r12 * cz;
                double ud = vd + r20 * cx + r21 * cy + r22 * cz;
                double fz = gk * pd + gc * ud;
                if (fz < 0.0) fz = 0.0;
                double fx, fy;
                if (!fa_has[i]) {
                    fx = -gct * un;
                    fy = -gct * ue;
                } else {
                    fx = -gkt * (pn - fanc[i][0]) - gct * un;
                    fy = -gkt * (pe - fanc[i][1]) - gct * ue;
                }
                double trial = sqrt(fx * fx + fy * fy);
                double cap = gmu * fz;
                if (trial > cap) {
                    double sc = cap / trial;
                    fx *= sc;
                    fy *= sc;
                }
                fz = -fz;
                fn_ += fx;
                fe_ += fy;
                fd_ += fz;
                add_moment(R, fx, fy, fz, rx, ry, rz, t);
            }
        }
        const double d3 = fn_ * inv_m, d4 = fe_ * inv_m, d5 = fd_ * inv_m + g;
        if (lock) {
            d6 = d7 = d8 = d9 = d10 = d11 = d12 = 0.0;
        } else {
            d6 = 0.5 * (-qx * wp - qy * wq - qz * wr);
            d7 = 0.5 * (qw * wp + qy * wr - qz * wq);
            d8 = 0.5 * (qw * wq - qx * wr + qz * wp);
            d9 = 0.5 * (qw * wr + qx * wq - qy * wp);
            d10 = (t[0] - cp * wq * wr) / ixx;
            d11 = (t[1] - cq * wr * wp) / iyy;
            d12 = (t[2] - cr * wp * wq) / izz;
        }
        const double deriv[13] = {vn, ve, vd, d3, d4, d5, d6, d7, d8, d9, d10, d11, d12};
        if (stage == 3) { /* k4: used as it is */
            memcpy(kd, deriv, sizeof deriv);
            break;
        }
        if (stage == 0 && first_only) return list_of(deriv, 13);
        memcpy(stage == 0 ? ka : stage == 1 ? kb : kc, deriv, sizeof deriv);
        const double h = stage == 2 ? dt_s : h2;
        for (int i = 0; i < 13; i++) x[i] = s[i] + h * deriv[i];
    }
    const double h6 = dt_s / 6.0;
    double out[13];
    for (int i = 0; i < 13; i++) out[i] = s[i] + h6 * (ka[i] + 2.0 * (kb[i] + kc[i]) + kd[i]);
    const double qw = out[6], qx = out[7], qy = out[8], qz = out[9];
    double n = sqrt(qw * qw + qx * qx + qy * qy + qz * qz);
    if (n > 0.0) {
        double inv = 1.0 / n;
        out[6] = qw * inv;
        out[7] = qx * inv;
        out[8] = qy * inv;
        out[9] = qz * inv;
    }
    return list_of(out, 13);
}

static PyMethodDef methods[] = {
    {"rk4", (PyCFunction)(void (*)(void))rk4, METH_FASTCALL, "World._rk4 in C (see the module's source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_kernel",
    .m_doc = "World._rk4 in C.",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
