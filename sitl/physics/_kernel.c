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

/* a list (as_tuple 0) or a tuple (1) of the n doubles v */
static PyObject *floats_of(const double *v, int n, int as_tuple) {
    PyObject *out = as_tuple ? PyTuple_New(n) : PyList_New(n);
    if (out == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        if (as_tuple)
            PyTuple_SET_ITEM(out, i, f);
        else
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
        if (stage == 0 && first_only) return floats_of(deriv, 13, 0);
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
    return floats_of(out, 13, 0);
}

/* ---- the emulated autopilot's attitude loop (sitl/autopilot/attitude.py), the same arithmetic in the same order:
 * thrust_heading_rotation_angles(target, body), rate_targets(target_q, body, target_rates, angle_p, angle_accel,
 * rate_max, gyro_z, dt), shaped_rates(q, desired_q, rates_in, rate_max, rate_limited, cur, accel, p, dt_s) and
 * advanced_attitude(q, rates, dt_s), each bit for bit its Python namesake (`_rate_targets`, ...) for finite inputs
 * (tests/sitl/test_kernel.py) */

/* Python's `x ** 2` calls the C library's pow; through a pointer, so that the compiler does not make it x * x */
static double (*volatile py_pow)(double, double) = pow;

/* whether a function `name` taking n arguments got nargs (else a TypeError is set) */
static int nargs_is(Py_ssize_t nargs, Py_ssize_t n, const char *name) {
    if (nargs == n) return 1;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments", name, n);
    return 0;
}

/* quat_mul, quat_rotate, quat_to_rotation_vector and quat_from_rotation_vector in attitude.py: out = a b, q v q*,
 * q's axis * angle and its inverse */
static void quat_mul(const double a[4], const double b[4], double out[4]) {
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
}

static void quat_rotate(const double q[4], const double v[3], double out[3]) {
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    const double tx = 2.0 * (y * v[2] - z * v[1]), ty = 2.0 * (z * v[0] - x * v[2]), tz = 2.0 * (x * v[1] - y * v[0]);
    out[0] = v[0] + w * tx + (y * tz - z * ty);
    out[1] = v[1] + w * ty + (z * tx - x * tz);
    out[2] = v[2] + w * tz + (x * ty - y * tx);
}

static void rotation_vector(const double q[4], double out[3]) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    if (w < 0.0) w = -w, x = -x, y = -y, z = -z;
    const double sin_half = sqrt(x * x + y * y + z * z);
    if (sin_half < 1e-12) {
        out[0] = 2.0 * x, out[1] = 2.0 * y, out[2] = 2.0 * z;
        return;
    }
    const double k = 2.0 * atan2(sin_half, w) / sin_half;
    out[0] = x * k, out[1] = y * k, out[2] = z * k;
}

static void quat_from_rotation_vector(const double v[3], double out[4]) {
    const double angle = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    if (angle < 1e-12) {
        out[0] = 1.0, out[1] = 0.5 * v[0], out[2] = 0.5 * v[1], out[3] = 0.5 * v[2];
        return;
    }
    const double s = sin(0.5 * angle) / angle;
    out[0] = cos(0.5 * angle), out[1] = v[0] * s, out[2] = v[1] * s, out[3] = v[2] * s;
}

/* thrust_heading_rotation_angles in attitude.py: the error into err, the thrust error angle returned */
static double thrust_heading(const double target[4], const double body[4], double err[3]) {
    static const double up[3] = {0.0, 0.0, -1.0};
    double t[3], b[3];
    quat_rotate(target, up, t);
    quat_rotate(body, up, b);
    const double c0 = b[1] * t[2] - b[2] * t[1], c1 = b[2] * t[0] - b[0] * t[2], c2 = b[0] * t[1] - b[1] * t[0];
    double dot = b[0] * t[0] + b[1] * t[1] + b[2] * t[2];
    dot = dot < 1.0 ? dot : 1.0;
    const double thrust_error = acos(dot > -1.0 ? dot : -1.0);
    const double length = sqrt(py_pow(c0, 2.0) + py_pow(c1, 2.0) + py_pow(c2, 2.0));
    double axis[3] = {0.0, 0.0, -1.0};
    if (!(length < 1e-12 || thrust_error == 0.0)) axis[0] = c0 / length, axis[1] = c1 / length, axis[2] = c2 / length;
    const double body_conj[4] = {body[0], -body[1], -body[2], -body[3]};
    double v[3], correction[4], r[3], rz[3], heading[4], h[4];
    quat_rotate(body_conj, axis, v);
    v[0] *= thrust_error, v[1] *= thrust_error, v[2] *= thrust_error;
    quat_from_rotation_vector(v, correction);
    rotation_vector(correction, r);
    const double correction_conj[4] = {correction[0], -correction[1], -correction[2], -correction[3]};
    quat_mul(correction_conj, body_conj, h);
    quat_mul(h, target, heading);
    rotation_vector(heading, rz);
    err[0] = r[0], err[1] = r[1], err[2] = rz[2];
    return thrust_error;
}

/* the pair (a, b) of two new references (either NULL: an error is set), which it takes over */
static PyObject *pair_of(PyObject *a, PyObject *b) {
    PyObject *out = a != NULL && b != NULL ? PyTuple_Pack(2, a, b) : NULL;
    Py_XDECREF(a);
    Py_XDECREF(b);
    return out;
}

/* thrust_heading_rotation_angles in attitude.py: ((x, y, z) error, thrust error angle) */
static PyObject *thrust_heading_rotation_angles(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    double target[4], body[4], err[3];
    if (!nargs_is(nargs, 2, "thrust_heading_rotation_angles") || get_doubles(args[0], target, 4, "target") < 0 ||
        get_doubles(args[1], body, 4, "body") < 0)
        return NULL;
    const double angle = thrust_heading(target, body, err);
    return pair_of(floats_of(err, 3, 1), PyFloat_FromDouble(angle));
}

/* sqrt_controller in attitude.py */
static double sqrt_controller(double error, double p, double second_ord_lim, double dt_s) {
    double rate;
    if (second_ord_lim <= 0.0) {
        rate = error * p;
    } else if (p == 0.0) {
        rate = copysign(sqrt(2.0 * second_ord_lim * fabs(error)), error);
    } else {
        const double linear_dist = second_ord_lim / (p * p);
        if (error > linear_dist) {
            rate = sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0));
        } else if (error < -linear_dist) {
            rate = -sqrt(2.0 * second_ord_lim * (-error - linear_dist / 2.0));
        } else {
            rate = error * p;
        }
    }
    const double bound = fabs(error) / dt_s;
    rate = rate < bound ? rate : bound;
    return rate > -bound ? rate : -bound;
}

/* _shaped_rate in attitude.py */
static double shaped_rate(double error, double p, double accel_max, double target_rate, double desired_rate,
                          double rate_max, double dt_s) {
    double rate = desired_rate + sqrt_controller(error, p, accel_max, dt_s);
    if (rate_max > 0.0) {
        rate = rate < rate_max ? rate : rate_max;
        rate = rate > -rate_max ? rate : -rate_max;
    }
    if (accel_max > 0.0) {
        const double delta = accel_max * dt_s, hi = target_rate + delta, lo = target_rate - delta;
        rate = rate < hi ? rate : hi;
        rate = rate > lo ? rate : lo;
    }
    return rate;
}

/* limit v to +-m where m > 0 (ang_vel_limit) */
static double rate_limit(double v, double m) {
    if (!(m > 0.0)) return v;
    v = v < m ? v : m;
    return v > -m ? v : -m;
}

/* _shaped_rates in attitude.py: the shaped target's new body rates */
static PyObject *shaped_rates(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    double q[4], desired[4], v[3], rmax[3], cur[3], accel[3];
    if (!nargs_is(nargs, 9, "shaped_rates") || get_doubles(args[0], q, 4, "q") < 0 ||
        get_doubles(args[1], desired, 4, "desired_q") < 0 || get_doubles(args[2], v, 3, "rates_in") < 0 ||
        get_doubles(args[3], rmax, 3, "rate_max") < 0 || get_doubles(args[5], cur, 3, "cur") < 0 ||
        get_doubles(args[6], accel, 3, "accel") < 0)
        return NULL;
    const int limited = PyObject_IsTrue(args[4]);
    const double p = PyFloat_AsDouble(args[7]), dt_s = PyFloat_AsDouble(args[8]);
    if (limited < 0 || PyErr_Occurred()) return NULL;
    const double q_conj[4] = {q[0], -q[1], -q[2], -q[3]};
    double err_q[4], err[3], ff[3], out[3];
    quat_mul(q_conj, desired, err_q);
    rotation_vector(err_q, err);
    if (limited)
        for (int i = 0; i < 3; i++) v[i] = rate_limit(v[i], rmax[i]);
    quat_rotate(err_q, v, ff);
    for (int i = 0; i < 3; i++) out[i] = shaped_rate(err[i], p, accel[i], cur[i], ff[i], rmax[i], dt_s);
    return floats_of(out, 3, 1);
}

/* _advanced_attitude in attitude.py: q turned by the body rates over dt_s, normalised */
static PyObject *advanced_attitude(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    double q[4], r[3], turn[4], m[4];
    if (!nargs_is(nargs, 3, "advanced_attitude") || get_doubles(args[0], q, 4, "q") < 0 ||
        get_doubles(args[1], r, 3, "rates") < 0)
        return NULL;
    const double dt_s = PyFloat_AsDouble(args[2]);
    if (dt_s == -1.0 && PyErr_Occurred()) return NULL;
    const double v[3] = {r[0] * dt_s, r[1] * dt_s, r[2] * dt_s};
    quat_from_rotation_vector(v, turn);
    quat_mul(q, turn, m);
    const double n = sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2] + m[3] * m[3]);
    const double out[4] = {m[0] / n, m[1] / n, m[2] / n, m[3] / n};
    return floats_of(out, 4, 1);
}

/* _rate_targets in attitude.py: ((x, y, z) attitude error, (x, y, z) body rate targets) */
static PyObject *rate_targets(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    double target[4], body[4], rates[3], angle_p[3], angle_accel[3], rmax[3], err[3], ff[3], t[3], m[4];
    if (!nargs_is(nargs, 8, "rate_targets") || get_doubles(args[0], target, 4, "target_q") < 0 ||
        get_doubles(args[1], body, 4, "body") < 0 || get_doubles(args[2], rates, 3, "target_rates") < 0 ||
        get_doubles(args[3], angle_p, 3, "angle_p") < 0 || get_doubles(args[4], angle_accel, 3, "angle_accel") < 0 ||
        get_doubles(args[5], rmax, 3, "rate_max") < 0)
        return NULL;
    const double gyro_z = PyFloat_AsDouble(args[6]), dt = PyFloat_AsDouble(args[7]);
    if (PyErr_Occurred()) return NULL;
    const double thrust_err = thrust_heading(target, body, err);
    for (int i = 0; i < 3; i++) t[i] = rate_limit(sqrt_controller(err[i], angle_p[i], angle_accel[i], dt), rmax[i]);
    const double body_conj[4] = {body[0], -body[1], -body[2], -body[3]};
    quat_mul(body_conj, target, m);
    quat_rotate(m, rates, ff);
    for (int i = 0; i < 3; i++) t[i] = t[i] + ff[i];
    const double limit = 30.0 * (Py_MATH_PI / 180.0); /* THRUST_ERROR_ANGLE_RAD: math.radians(30.0) */
    if (thrust_err > 2.0 * limit) {
        t[2] = gyro_z;
    } else if (thrust_err > limit) {
        const double k = 1.0 - (thrust_err - limit) / limit;
        t[2] = gyro_z * (1.0 - k) + t[2] * k;
    }
    return pair_of(floats_of(err, 3, 1), floats_of(t, 3, 1));
}

/* ---- the emulated autopilot's motor mixer (sitl/autopilot/mixer.py): mix_core(roll, pitch, yaw, throttle, spool,
 * avg_max, lift_max, v_filt, compensated, consts), `_mix_core` bit for bit for finite inputs
 * (tests/sitl/test_kernel.py) */

/* mixer.QUAD_X_FACTORS: (roll, pitch, yaw) per motor */
static const double QUAD_X[4][3] = {{-0.5, 0.5, 0.5}, {0.5, -0.5, 0.5}, {0.5, 0.5, -0.5}, {-0.5, -0.5, -0.5}};

/* _yaw_allowed in mixer.py */
static double yaw_allowed(double yaw, double best_rpy, const double rp[4], double headroom) {
    double allowed = 1.0;
    for (int i = 0; i < 4; i++) {
        const double yi = QUAD_X[i][2];
        double room = yaw * yi > 0.0 ? 1.0 - (best_rpy + rp[i]) : best_rpy + rp[i];
        room = (0.0 > room ? 0.0 : room) / fabs(yi);
        allowed = room < allowed ? room : allowed;
    }
    return headroom > allowed ? headroom : allowed;
}

/* _desaturate in mixer.py: the collective returned, the scale into *scale, the limits it sets or-ed into lims */
static double desaturate(const double v[4], double throttle, double avg_max, double *scale_out, int lims[4]) {
    double low = v[0], high = v[0];
    for (int i = 1; i < 4; i++) {
        if (v[i] < low) low = v[i];
        if (v[i] > high) high = v[i];
    }
    double scale = 1.0;
    if (high - low > 1.0) scale = 1.0 / (high - low);
    if (avg_max + low < 0.0) {
        const double s = -avg_max / low;
        scale = s < scale ? s : scale;
    }
    low *= scale;
    high *= scale;
    const double best_rpy = -low;
    double thr_adj = throttle - best_rpy;
    if (scale < 1.0) {
        lims[0] = lims[1] = 1;
        lims[3] |= thr_adj > 0.0;
        thr_adj = 0.0;
    } else if (thr_adj < 0.0) {
        thr_adj = 0.0;
        lims[2] = 1;
    } else if (thr_adj > 1.0 - (best_rpy + high)) {
        thr_adj = 1.0 - (best_rpy + high);
        lims[3] = 1;
    }
    *scale_out = scale;
    return best_rpy + thr_adj;
}

static double clamp(double v, double lo, double hi) { return v < lo ? lo : v > hi ? hi : v; }

/* _pwm and _compensated_pwm in mixer.py: the PWMs of the fractions f (thrust = lift_max f when compensated) */
static void mixer_pwm(const double f[4], int compensated, double lift_max, double v_filt, const double k[6],
                      double pwm[4], double thrust[4]) {
    const double expo = k[1], spin_min = k[2], span = k[3], pwm_min = k[4], pwm_span = k[5];
    const double a = 1.0 - expo, aa = a * a, e4 = 4.0 * expo, e2 = 2.0 * expo;
    for (int i = 0; i < 4; i++) {
        double t = compensated ? clamp(lift_max * f[i], 0.0, 1.0) : f[i];
        thrust[i] = compensated ? lift_max * f[i] : f[i];
        if (expo != 0.0) t = (-a + sqrt(aa + e4 * t)) / e2;
        if (compensated) {
            const double x = t / v_filt;
            t = 1.0 < x ? 1.0 : x;
        }
        pwm[i] = pwm_min + pwm_span * (spin_min + span * t);
    }
}

/* _mix_core in mixer.py: (PWMs, thrust fractions, limit_rp, limit_yaw, limit_lower, limit_upper) */
static PyObject *mix_core(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    double in[8], k[6];
    if (!nargs_is(nargs, 10, "mix_core")) return NULL;
    for (int i = 0; i < 8; i++) {
        in[i] = PyFloat_AsDouble(args[i]);
        if (in[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    const int compensated = PyObject_IsTrue(args[8]);
    if (compensated < 0 || get_doubles(args[9], k, 6, "consts") < 0) return NULL;
    double roll = clamp(in[0], -1.0, 1.0), pitch = clamp(in[1], -1.0, 1.0), yaw = clamp(in[2], -1.0, 1.0);
    double throttle = in[3], avg_max = in[5];
    const double spool = in[4], lift_max = in[6], v_filt = in[7];
    double throttle_max = spool;
    if (compensated) {
        const double gain = 1.0 / lift_max;
        roll = roll * gain, pitch = pitch * gain, yaw = yaw * gain;
        throttle = throttle * gain, throttle_max = spool * gain;
    }
    int lims[4] = {0, 0, 0, 0}; /* roll-pitch, yaw, lower, upper */
    if (throttle <= 0.0) throttle = 0.0, lims[2] = 1;
    if (throttle >= throttle_max) throttle = throttle_max, lims[3] = 1;
    avg_max = avg_max < throttle ? throttle : avg_max > throttle_max ? throttle_max : avg_max;
    const double best_rpy = avg_max < 0.5 ? avg_max : 0.5;
    double rp[4], v[4], f[4], pwm[4], thrust[4], scale;
    for (int i = 0; i < 4; i++) rp[i] = roll * QUAD_X[i][0] + pitch * QUAD_X[i][1];
    const double allowed = yaw_allowed(yaw, best_rpy, rp, k[0]);
    if (fabs(yaw) > allowed) {
        yaw = yaw < -allowed ? -allowed : yaw > allowed ? allowed : yaw;
        lims[1] = 1;
    }
    for (int i = 0; i < 4; i++) v[i] = rp[i] + yaw * QUAD_X[i][2];
    const double collective = desaturate(v, throttle, avg_max, &scale, lims);
    for (int i = 0; i < 4; i++) f[i] = clamp(collective + scale * v[i], 0.0, 1.0);
    if (spool < 1.0) lims[0] = lims[1] = lims[2] = lims[3] = 1;
    mixer_pwm(f, compensated, lift_max, v_filt, k, pwm, thrust);
    PyObject *p = floats_of(pwm, 4, 1), *t = floats_of(thrust, 4, 1);
    if (p == NULL || t == NULL) {
        Py_XDECREF(p);
        Py_XDECREF(t);
        return NULL;
    }
    return Py_BuildValue("(NNOOOO)", p, t, lims[0] ? Py_True : Py_False, lims[1] ? Py_True : Py_False,
                         lims[2] ? Py_True : Py_False, lims[3] ? Py_True : Py_False);
}

static PyMethodDef methods[] = {
    {"rk4", (PyCFunction)(void (*)(void))rk4, METH_FASTCALL, "World._rk4 in C (see the module's source)."},
    {"thrust_heading_rotation_angles", (PyCFunction)(void (*)(void))thrust_heading_rotation_angles, METH_FASTCALL,
     "attitude.thrust_heading_rotation_angles in C."},
    {"shaped_rates", (PyCFunction)(void (*)(void))shaped_rates, METH_FASTCALL, "attitude._shaped_rates in C."},
    {"mix_core", (PyCFunction)(void (*)(void))mix_core, METH_FASTCALL, "mixer._mix_core in C."},
    {"rate_targets", (PyCFunction)(void (*)(void))rate_targets, METH_FASTCALL, "attitude._rate_targets in C."},
    {"advanced_attitude", (PyCFunction)(void (*)(void))advanced_attitude, METH_FASTCALL,
     "attitude._advanced_attitude in C."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_kernel",
    .m_doc = "World._rk4 and the autopilot's attitude-loop geometry and mixer in C.",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&module); }
