/* The simulator's compiled kernels: the 240 Hz onboard step and the synthetic MAST's 1 kHz block.
 *
 * Two twins, each beside its Python original and held to it by tests:
 *
 *   Onboard      the physics steps of sim/quadrotor.py (QuadrotorSim._step_python): body rates
 *                from pybullet's state, PX4's rate controller and control allocation (sim/px4_onboard.py:
 *                RateController.step, allocate, saturation_flags), the first-order motors, the rotor
 *                forces and torques, Craig et al.'s drag (flowdrone_app/core/aero.py), rotated into the
 *                world. The same IEEE double operations in the same order as the Python, no fused
 *                multiply-add (setup.py builds it with -ffp-contract=off): the results are the Python's,
 *                bit for bit (tests/test_sim_kernel.py). run() makes the loop's pybullet calls itself,
 *                the same calls with the same arguments in the same order, through their Python API.
 *   steady_wind, relative_air and Mast
 *                SimDaq.read_new's 1 kHz block: StepGust's wind at the sample instants where its mean
 *                speed is steady (numpy.interp's arithmetic, bit for bit), the relative air at the MAST,
 *                and SyntheticMast.sample's static response, dynamics, noise, drift and ADC (sim/mast.py,
 *                flowdrone_app/sensing/mast_model.py). The MAST uses libm's tanh, atan2 and pow, which
 *                may differ from numpy's own vectorized ones in the last bits (on AVX-512 machines numpy
 *                uses SVML): to ~1e-15 relative, and after the 12-bit ADC a sample differs by one count
 *                where a value lies on a count boundary (tests/test_sim_kernel.py bounds both).
 *
 * Arrays are taken through the buffer protocol (float64, C-contiguous); no numpy headers are needed.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <string.h>

/* ---------------------------------------------------------------------------------------------- */
/* Onboard: PX4's rate loop and allocation, the motors, rotor forces and drag for one physics step. */

typedef struct {
    PyObject_HEAD
    /* rate controller (RateGains, RateController) */
    double kp[3], ki[3], kd[3], int_lim[3];
    double dterm_cutoff_hz, i_factor_scale;
    /* motors and rotors (QuadrotorParams) */
    double kf, km, w_max, w_min, motor_alpha;
    double rot_x[4], rot_y[4], yaw_sign[4];
    /* drag (DragModel); has_drag 0: none */
    int has_drag;
    double bluff, induced;
    /* state: the rate controller's, the allocator's flags, the motors' speeds */
    double integral[3];
    int has_prev;
    double rate_prev[3];
    double rate_dot[3];
    int sat_pos[3], sat_neg[3];
    double unallocated[3];
    double omega[4];
    /* the latched setpoint and the step */
    double cmd_rate[3], cmd_thrust, dt;
    /* the wind, where it is a StepGust (set_gust); else the caller passes it each step */
    int has_gust;
    double g_start, g_base, g_top, g_slope, g_high, g_dip_after, g_dip_depth, g_dip_duration, g_end;
    double g_ux, g_uy, g_turb_dt;
    double *g_turb; /* NULL: no turbulence */
    Py_ssize_t g_turb_n;
} Onboard;

/* sim/wind.py StepGust.velocity_xyz (speed_m_s, Turbulence.at), operation for operation */
static void gust_at(const Onboard *k, double t, double *out) {
    double speed;
    if (t < k->g_start || t >= k->g_end) {
        speed = k->g_base;
    } else if (t < k->g_high) {
        speed = k->g_base + k->g_slope * (t - k->g_start);
    } else {
        speed = k->g_top;
        double dip_t = t - (k->g_high + k->g_dip_after);
        if (k->g_dip_duration > 0.0 && 0.0 <= dip_t && dip_t < k->g_dip_duration)
            speed -= k->g_dip_depth * 0.5 * (1 - cos(2 * M_PI * dip_t / k->g_dip_duration));
        speed = 0.0 > speed ? 0.0 : speed; /* Python's max(speed, 0.0) */
    }
    if (k->g_turb != NULL && k->g_top > 0.0) {
        const double *s = k->g_turb;
        double x = t / k->g_turb_dt, turb;
        Py_ssize_t i = (Py_ssize_t)x; /* int(x): toward zero */
        if (i < 0) {
            turb = s[0];
        } else if (i >= k->g_turb_n - 1) {
            turb = s[k->g_turb_n - 1];
        } else {
            double f = x - (double)i;
            turb = s[i] * (1 - f) + s[i + 1] * f;
        }
        speed = speed + turb * speed / k->g_top;
        speed = 0.0 > speed ? 0.0 : speed;
    }
    out[0] = k->g_ux * speed;
    out[1] = k->g_uy * speed;
    out[2] = 0.0;
}

static double MIX; /* 1.0 / math.sqrt(2.0), set at import */
static double ROLL[4], PITCH[4]; /* the normalized mix's columns (sim/px4_onboard.py _ROLL, _PITCH) */
static const double TORQUE_ACHIEVED_NORM_SQ = 1e-6;

static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* Python's min(u) and max(u) over four floats (NaN behaves as the builtins do) */
static double min4(const double *u) {
    double m = u[0];
    for (int i = 1; i < 4; i++)
        if (u[i] < m) m = u[i];
    return m;
}
static double max4(const double *u) {
    double m = u[0];
    for (int i = 1; i < 4; i++)
        if (u[i] > m) m = u[i];
    return m;
}

static double desaturation_gain(const double *u, const double *d, double u_max) {
    double k_min = 0.0, k_max = 0.0, k;
    for (int i = 0; i < 4; i++) {
        if (u[i] < 0.0)
            k = (0.0 - u[i]) / d[i];
        else if (u[i] > u_max)
            k = (u_max - u[i]) / d[i];
        else
            continue;
        if (k < k_min) k_min = k;
        if (k > k_max) k_max = k;
    }
    return k_min + k_max;
}

static void desaturate(double *u, const double *d, double u_max, int increase_only) {
    if (min4(u) >= 0.0 && max4(u) <= u_max) return;
    double gain = desaturation_gain(u, d, u_max);
    if (increase_only && gain < 0.0) return;
    for (int i = 0; i < 4; i++) u[i] = u[i] + gain * d[i];
    gain = 0.5 * desaturation_gain(u, d, u_max);
    for (int i = 0; i < 4; i++) u[i] = u[i] + gain * d[i];
}

static int in01(const double *u) {
    return 0.0 <= u[0] && u[0] <= 1.0 && 0.0 <= u[1] && u[1] <= 1.0 && 0.0 <= u[2] && u[2] <= 1.0 &&
           0.0 <= u[3] && u[3] <= 1.0;
}

/* sim/px4_onboard.py allocate(): returns 1 on the unsaturated fast path (unallocated exactly 0) */
static int allocate(const double *torque, double thrust, double *u, double *unallocated) {
    static const double YAW[4] = {1.0, 1.0, -1.0, -1.0};
    static const double THRUST_Z[4] = {-1.0, -1.0, -1.0, -1.0};
    const double yaw_max = 1.0 + (1.0 - 0.0) * 0.15;
    double roll = torque[0], pitch = torque[1], yaw = torque[2];
    double r = MIX * roll, p = MIX * pitch;
    u[0] = thrust - r + p;
    u[1] = thrust + r - p;
    u[2] = thrust + r + p;
    u[3] = thrust - r - p;
    if (in01(u)) {
        u[0] = u[0] + yaw;
        u[1] = u[1] + yaw;
        u[2] = u[2] - yaw;
        u[3] = u[3] - yaw;
        if (in01(u)) {
            unallocated[0] = unallocated[1] = unallocated[2] = 0.0;
            return 1;
        }
    } else {
        desaturate(u, THRUST_Z, 1.0, 1);
        desaturate(u, ROLL, 1.0, 0);
        desaturate(u, PITCH, 1.0, 0);
        u[0] = u[0] + yaw;
        u[1] = u[1] + yaw;
        u[2] = u[2] - yaw;
        u[3] = u[3] - yaw;
    }
    desaturate(u, YAW, yaw_max, 0);
    desaturate(u, THRUST_Z, 1.0, 1);
    for (int i = 0; i < 4; i++) u[i] = clamp(u[i], 0.0, 1.0);
    double s12 = u[0] + u[1], d12 = u[0] - u[1], s34 = u[2] + u[3], d34 = u[2] - u[3];
    unallocated[0] = roll - (d34 - d12) * (0.5 * MIX);
    unallocated[1] = pitch - (d12 + d34) * (0.5 * MIX);
    unallocated[2] = yaw - (s12 - s34) * 0.25;
    return 0;
}

/* sim/px4_onboard.py RateController.step (saturated=False) */
static void rate_step(Onboard *k, const double *rate, double *t) {
    double dt = k->dt;
    double *rd = k->rate_dot;
    if (k->has_prev) {
        double alpha = dt / (dt + 1.0 / (2.0 * M_PI * k->dterm_cutoff_hz));
        for (int a = 0; a < 3; a++) rd[a] += alpha * ((rate[a] - k->rate_prev[a]) / dt - rd[a]);
    }
    k->has_prev = 1;
    double e[3];
    for (int a = 0; a < 3; a++) {
        k->rate_prev[a] = rate[a];
        e[a] = k->cmd_rate[a] - rate[a];
    }
    for (int a = 0; a < 3; a++) t[a] = k->kp[a] * e[a] + k->integral[a] - k->kd[a] * rd[a];
    double check = t[0] + t[1] + t[2];
    if (check - check != 0.0)
        for (int a = 0; a < 3; a++)
            if (!isfinite(t[a])) t[a] = 0.0;
    for (int a = 0; a < 3; a++) {
        double err = e[a];
        if ((k->sat_pos[a] && err > 0.0) || (k->sat_neg[a] && err < 0.0)) err = 0.0;
        double x = err / k->i_factor_scale;
        double i_factor = 1.0 - x * x;
        if (i_factor < 0.0) i_factor = 0.0;
        double v = k->integral[a] + i_factor * k->ki[a] * err * dt;
        if (v - v == 0.0) {
            double la = k->int_lim[a];
            k->integral[a] = v < -la ? -la : (v > la ? la : v);
        }
    }
}

/* One physics step: orn (x, y, z, w), vel and ang (world) as pybullet gives them, the wind (world)
 * or NULL; writes the world force and torque. */
static void onboard_step(Onboard *k, const double *q, const double *vel, const double *ang,
                         const double *wind, double *force_w, double *torque_w) {
    /* pybullet.getMatrixFromQuaternion (btMatrix3x3::setRotation), operation for operation */
    double x = q[0], y = q[1], z = q[2], w = q[3];
    double d = x * x + y * y + z * z + w * w;
    double s = 2.0 / d;
    double xs = x * s, ys = y * s, zs = z * s;
    double wx = w * xs, wy = w * ys, wz = w * zs;
    double xx = x * xs, xy = x * ys, xz = x * zs;
    double yy = y * ys, yz = y * zs, zz = z * zs;
    double r00 = 1.0 - (yy + zz), r01 = xy - wz, r02 = xz + wy;
    double r10 = xy + wz, r11 = 1.0 - (xx + zz), r12 = yz - wx;
    double r20 = xz - wy, r21 = yz + wx, r22 = 1.0 - (xx + yy);
    /* body rates FLU = R^T w_world, then FRD for the autopilot */
    double bx = r00 * ang[0] + r10 * ang[1] + r20 * ang[2];
    double by = r01 * ang[0] + r11 * ang[1] + r21 * ang[2];
    double bz = r02 * ang[0] + r12 * ang[1] + r22 * ang[2];
    double rate_frd[3] = {bx, -by, -bz};
    double torque[3], u[4];
    rate_step(k, rate_frd, torque);
    int fast = allocate(torque, clamp(k->cmd_thrust, 0.0, 1.0), u, k->unallocated);
    if (fast) {
        for (int a = 0; a < 3; a++) k->sat_pos[a] = k->sat_neg[a] = 0;
    } else {
        double ux = k->unallocated[0], uy = k->unallocated[1], uz = k->unallocated[2];
        int achieved = ux * ux + uy * uy + uz * uz < TORQUE_ACHIEVED_NORM_SQ;
        for (int a = 0; a < 3; a++) {
            k->sat_pos[a] = !achieved && k->unallocated[a] > (double)FLT_EPSILON;
            k->sat_neg[a] = !achieved && k->unallocated[a] < -(double)FLT_EPSILON;
        }
    }
    /* motors: Python's min(max(w_max * sqrt(u), w_min), w_max), first order */
    double *o = k->omega, t[4];
    for (int i = 0; i < 4; i++) {
        double target = k->w_max * sqrt(u[i]);
        if (k->w_min > target) target = k->w_min;
        if (k->w_max < target) target = k->w_max;
        o[i] += k->motor_alpha * (target - o[i]);
    }
    for (int i = 0; i < 4; i++) t[i] = k->kf * o[i] * o[i];
    double tx = k->rot_y[0] * t[0] + k->rot_y[1] * t[1] + k->rot_y[2] * t[2] + k->rot_y[3] * t[3];
    double ty = -(k->rot_x[0] * t[0] + k->rot_x[1] * t[1] + k->rot_x[2] * t[2] + k->rot_x[3] * t[3]);
    double tz = (k->yaw_sign[0] * t[0] + k->yaw_sign[1] * t[1] + k->yaw_sign[2] * t[2] +
                 k->yaw_sign[3] * t[3]) *
                (k->km / k->kf);
    double fx = 0.0, fy = 0.0, fz = t[0] + t[1] + t[2] + t[3];
    if (wind != NULL) {
        double ax = wind[0] - vel[0], ay = wind[1] - vel[1], az = wind[2] - vel[2];
        double vx = r00 * ax + r10 * ay + r20 * az;
        double vy = r01 * ax + r11 * ay + r21 * az;
        double vz = r02 * ax + r12 * ay + r22 * az;
        double k_bluff = k->bluff * sqrt(vx * vx + vy * vy + vz * vz);
        double k_ind = k->induced * (o[0] + o[1] + o[2] + o[3]);
        fx = fx + (k_bluff + k_ind) * vx;
        fy = fy + (k_bluff + k_ind) * vy;
        fz = fz + k_bluff * vz;
    }
    force_w[0] = r00 * fx + r01 * fy + r02 * fz;
    force_w[1] = r10 * fx + r11 * fy + r12 * fz;
    force_w[2] = r20 * fx + r21 * fy + r22 * fz;
    torque_w[0] = r00 * tx + r01 * ty + r02 * tz;
    torque_w[1] = r10 * tx + r11 * ty + r12 * tz;
    torque_w[2] = r20 * tx + r21 * ty + r22 * tz;
}

/* n floats from a sequence (tuple or list) */
static int read_floats(PyObject *seq, double *out, Py_ssize_t n, const char *name) {
    PyObject *fast = PySequence_Fast(seq, name);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values, got %zd", name, n,
                     PySequence_Fast_GET_SIZE(fast));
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

static int read_flags(PyObject *seq, int *out, const char *name) {
    PyObject *fast = PySequence_Fast(seq, name);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != 3) {
        PyErr_Format(PyExc_ValueError, "%s: expected 3 flags", name);
        Py_DECREF(fast);
        return -1;
    }
    for (int i = 0; i < 3; i++) {
        int v = PyObject_IsTrue(PySequence_Fast_GET_ITEM(fast, i));
        if (v < 0) {
            Py_DECREF(fast);
            return -1;
        }
        out[i] = v;
    }
    Py_DECREF(fast);
    return 0;
}

static PyObject *tuple3(const double *v) {
    return Py_BuildValue("(ddd)", v[0], v[1], v[2]);
}

static PyObject *flags3(const int *v) {
    return Py_BuildValue("(OOO)", v[0] ? Py_True : Py_False, v[1] ? Py_True : Py_False,
                         v[2] ? Py_True : Py_False);
}

/* Onboard(p, i, d, int_lim, dterm_cutoff_hz, i_factor_scale, kf, km, w_max, w_min, motor_alpha,
 *         rotor_x, rotor_y, yaw_sign, drag) with drag None or (bluff, induced) */
static int Onboard_init(Onboard *self, PyObject *args, PyObject *kwds) {
    PyObject *p, *i, *d, *lim, *rx, *ry, *ys, *drag;
    if (!PyArg_ParseTuple(args, "OOOOdddddddOOOO", &p, &i, &d, &lim, &self->dterm_cutoff_hz,
                          &self->i_factor_scale, &self->kf, &self->km, &self->w_max, &self->w_min,
                          &self->motor_alpha, &rx, &ry, &ys, &drag))
        return -1;
    if (read_floats(p, self->kp, 3, "p") || read_floats(i, self->ki, 3, "i") ||
        read_floats(d, self->kd, 3, "d") || read_floats(lim, self->int_lim, 3, "int_lim") ||
        read_floats(rx, self->rot_x, 4, "rotor_x") || read_floats(ry, self->rot_y, 4, "rotor_y") ||
        read_floats(ys, self->yaw_sign, 4, "yaw_sign"))
        return -1;
    if (drag == Py_None) {
        self->has_drag = 0;
        self->bluff = self->induced = 0.0;
    } else {
        double dv[2];
        if (read_floats(drag, dv, 2, "drag")) return -1;
        self->has_drag = 1;
        self->bluff = dv[0];
        self->induced = dv[1];
    }
    self->dt = 0.0;
    self->has_gust = 0;
    PyMem_Free(self->g_turb); /* NULL from tp_new, or an earlier __init__'s */
    self->g_turb = NULL;
    return 0;
}

static void Onboard_dealloc(Onboard *self) {
    PyMem_Free(self->g_turb);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* set_gust(spec or None): spec = (start, base, top, slope, high_start, dip_start_after_high, dip_depth,
 * dip_duration, end, unit_x, unit_y, turbulence samples or None, turbulence dt), StepGust.kernel_spec():
 * run() then evaluates that gust itself. None: run() asks its wind_at for the wind. */
static PyObject *Onboard_set_gust(Onboard *self, PyObject *spec) {
    PyMem_Free(self->g_turb);
    self->g_turb = NULL;
    self->has_gust = 0;
    if (spec == Py_None) Py_RETURN_NONE;
    PyObject *turb;
    if (!PyArg_ParseTuple(spec, "dddddddddddOd", &self->g_start, &self->g_base, &self->g_top,
                          &self->g_slope, &self->g_high, &self->g_dip_after, &self->g_dip_depth,
                          &self->g_dip_duration, &self->g_end, &self->g_ux, &self->g_uy, &turb,
                          &self->g_turb_dt))
        return NULL;
    if (turb != Py_None) {
        Py_ssize_t n = PySequence_Size(turb);
        if (n < 0) return NULL;
        if (n < 1 || !(self->g_turb_dt > 0.0)) {
            PyErr_SetString(PyExc_ValueError, "turbulence: at least 1 sample and dt > 0");
            return NULL;
        }
        double *buf = PyMem_Malloc(n * sizeof(double));
        if (buf == NULL) return PyErr_NoMemory();
        if (read_floats(turb, buf, n, "turbulence") < 0) {
            PyMem_Free(buf);
            return NULL;
        }
        self->g_turb = buf;
        self->g_turb_n = n;
    }
    self->has_gust = 1;
    Py_RETURN_NONE;
}

/* wind(t): the set gust's wind at t (for the tests) */
static PyObject *Onboard_wind(Onboard *self, PyObject *arg) {
    double t = PyFloat_AsDouble(arg), w[3];
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    if (!self->has_gust) {
        PyErr_SetString(PyExc_RuntimeError, "no gust set");
        return NULL;
    }
    gust_at(self, t, w);
    return tuple3(w);
}

/* load(integral, rate_prev or None, rate_dot, saturation_positive, saturation_negative, unallocated,
 *      omega, command_rate_frd, command_thrust_norm, dt_s): the Python objects' state, before steps */
static PyObject *Onboard_load(Onboard *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError, "load() takes 10 arguments");
        return NULL;
    }
    if (read_floats(args[0], self->integral, 3, "integral")) return NULL;
    if (args[1] == Py_None) {
        self->has_prev = 0;
    } else {
        if (read_floats(args[1], self->rate_prev, 3, "rate_prev")) return NULL;
        self->has_prev = 1;
    }
    if (read_floats(args[2], self->rate_dot, 3, "rate_dot") ||
        read_flags(args[3], self->sat_pos, "saturation_positive") ||
        read_flags(args[4], self->sat_neg, "saturation_negative") ||
        read_floats(args[5], self->unallocated, 3, "unallocated") ||
        read_floats(args[6], self->omega, 4, "omega") ||
        read_floats(args[7], self->cmd_rate, 3, "command_rate"))
        return NULL;
    self->cmd_thrust = PyFloat_AsDouble(args[8]);
    if (self->cmd_thrust == -1.0 && PyErr_Occurred()) return NULL;
    self->dt = PyFloat_AsDouble(args[9]);
    if (self->dt == -1.0 && PyErr_Occurred()) return NULL;
    if (!(self->dt > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "dt_s must be > 0");
        return NULL;
    }
    Py_RETURN_NONE;
}

/* save() -> (integral, rate_prev or None, rate_dot, saturation_positive, saturation_negative,
 *            unallocated, omega) */
static PyObject *Onboard_save(Onboard *self, PyObject *unused) {
    PyObject *prev;
    if (self->has_prev) {
        prev = tuple3(self->rate_prev);
    } else {
        prev = Py_None;
        Py_INCREF(prev);
    }
    PyObject *out = Py_BuildValue("(NNNNNN(dddd))", tuple3(self->integral), prev, tuple3(self->rate_dot),
                                  flags3(self->sat_pos), flags3(self->sat_neg), tuple3(self->unallocated),
                                  self->omega[0], self->omega[1], self->omega[2], self->omega[3]);
    return out;
}

/* the two items of a pybullet pair result ((pos, orn) or (vel, ang)); borrowed references */
static int unpack_pair(PyObject *r, PyObject **a, PyObject **b, const char *what) {
    if (!PyTuple_Check(r) || PyTuple_GET_SIZE(r) != 2) {
        PyErr_Format(PyExc_TypeError, "%s: expected a pair", what);
        return -1;
    }
    *a = PyTuple_GET_ITEM(r, 0);
    *b = PyTuple_GET_ITEM(r, 1);
    return 0;
}

/* run(n, t_s, body, client, get_pose, get_velocity, apply_force, apply_torque, step_simulation,
 *     world_frame, wind_at or None) -> t_s after n steps: QuadrotorSim._step_python's loop, its pybullet
 * calls made from here (the same calls with the same arguments, in the same order) and its arithmetic
 * in onboard_step. The wind: the set gust, else wind_at(t) (a 3-tuple), else none (no drag). */
static PyObject *Onboard_run(Onboard *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "run() takes 11 arguments");
        return NULL;
    }
    if (!(self->dt > 0.0)) {
        PyErr_SetString(PyExc_RuntimeError, "run() before load()");
        return NULL;
    }
    Py_ssize_t n = PyLong_AsSsize_t(args[0]);
    if (n == -1 && PyErr_Occurred()) return NULL;
    double t = PyFloat_AsDouble(args[1]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    PyObject *body = args[2], *client = args[3], *get_pose = args[4], *get_velocity = args[5];
    PyObject *apply_force = args[6], *apply_torque = args[7], *step_sim = args[8], *world = args[9];
    PyObject *wind_at = args[10];
    PyObject *minus_one = PyLong_FromLong(-1);
    if (minus_one == NULL) return NULL;
    for (Py_ssize_t s = 0; s < n; s++) {
        PyObject *pair_args[2] = {body, client};
        PyObject *pose = PyObject_Vectorcall(get_pose, pair_args, 2, NULL);
        if (pose == NULL) goto fail;
        PyObject *velocity = PyObject_Vectorcall(get_velocity, pair_args, 2, NULL);
        if (velocity == NULL) {
            Py_DECREF(pose);
            goto fail;
        }
        PyObject *pos, *orn, *vel_o, *ang_o;
        double q[4], vel[3], ang[3], wind[3], f[3], tq[3];
        const double *wp = NULL;
        int bad = unpack_pair(pose, &pos, &orn, "pose") || unpack_pair(velocity, &vel_o, &ang_o, "velocity") ||
                  read_floats(orn, q, 4, "orn") || read_floats(vel_o, vel, 3, "vel") ||
                  read_floats(ang_o, ang, 3, "ang");
        if (!bad && self->has_drag) {
            if (self->has_gust) {
                gust_at(self, t, wind);
            } else {
                PyObject *t_obj = PyFloat_FromDouble(t), *w = NULL;
                if (t_obj != NULL) {
                    w = PyObject_CallOneArg(wind_at, t_obj);
                    Py_DECREF(t_obj);
                }
                bad = w == NULL || read_floats(w, wind, 3, "wind");
                Py_XDECREF(w);
            }
            wp = wind;
        }
        Py_DECREF(velocity);
        if (bad) {
            Py_DECREF(pose);
            goto fail;
        }
        onboard_step(self, q, vel, ang, wp, f, tq);
        PyObject *force = tuple3(f), *torque = tuple3(tq), *r1 = NULL, *r2 = NULL, *r3 = NULL;
        if (force != NULL && torque != NULL) {
            PyObject *fa[6] = {body, minus_one, force, pos, world, client};
            r1 = PyObject_Vectorcall(apply_force, fa, 6, NULL);
            if (r1 != NULL) {
                PyObject *ta[5] = {body, minus_one, torque, world, client};
                r2 = PyObject_Vectorcall(apply_torque, ta, 5, NULL);
                if (r2 != NULL) {
                    PyObject *sa[1] = {client};
                    r3 = PyObject_Vectorcall(step_sim, sa, 1, NULL);
                }
            }
        }
        Py_XDECREF(force);
        Py_XDECREF(torque);
        Py_XDECREF(r1);
        Py_XDECREF(r2);
        Py_DECREF(pose);
        if (r3 == NULL) goto fail;
        Py_DECREF(r3);
        t += self->dt;
    }
    Py_DECREF(minus_one);
    return PyFloat_FromDouble(t);
fail:
    Py_DECREF(minus_one);
    return NULL;
}

static PyMethodDef Onboard_methods[] = {
    {"load", (PyCFunction)(void (*)(void))Onboard_load, METH_FASTCALL, "Load the Python objects' state."},
    {"save", (PyCFunction)Onboard_save, METH_NOARGS, "The state, for the Python objects."},
    {"set_gust", (PyCFunction)Onboard_set_gust, METH_O, "The StepGust the steps evaluate (or None)."},
    {"run", (PyCFunction)(void (*)(void))Onboard_run, METH_FASTCALL,
     "n physics steps, pybullet's calls included; returns the time after them."},
    {"wind", (PyCFunction)Onboard_wind, METH_O, "The set gust's wind at a time."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject OnboardType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "sim._sim_kernel.Onboard",
    .tp_basicsize = sizeof(Onboard),
    .tp_dealloc = (destructor)Onboard_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Onboard_init,
    .tp_methods = Onboard_methods,
    .tp_doc = "PX4's rate loop and allocation, motors, rotor forces and drag for one physics step.",
};

/* ---------------------------------------------------------------------------------------------- */
/* The synthetic MAST's block. */

static int get_f64(PyObject *obj, Py_buffer *view, const char *name, int writable, Py_ssize_t rows,
                   Py_ssize_t cols) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->format == NULL || strcmp(view->format, "d") != 0 || view->itemsize != 8) {
        PyErr_Format(PyExc_TypeError, "%s: expected float64", name);
        PyBuffer_Release(view);
        return -1;
    }
    Py_ssize_t n = view->len / 8;
    if ((rows >= 0 && cols >= 0 && n != rows * cols) || (rows < 0 && cols > 0 && n % cols != 0)) {
        PyErr_Format(PyExc_ValueError, "%s: wrong size %zd", name, n);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* a sequence of 3 sequences of 3 floats (Kinematics.rot_rows) */
static int read_rows(PyObject *seq, double *out, const char *name) {
    PyObject *fast = PySequence_Fast(seq, name);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != 3) {
        PyErr_Format(PyExc_ValueError, "%s: expected 3 rows", name);
        Py_DECREF(fast);
        return -1;
    }
    for (int r = 0; r < 3; r++)
        if (read_floats(PySequence_Fast_GET_ITEM(fast, r), out + 3 * r, 3, name) < 0) {
            Py_DECREF(fast);
            return -1;
        }
    Py_DECREF(fast);
    return 0;
}

static int read_double(PyObject *obj, double *out) {
    *out = PyFloat_AsDouble(obj);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* relative_air(out (n, 3), t (n,), t_prev, span, v0, v1, r0, r1, rot_rows, wind (n, 3), h): SimDaq's
 * relative air at the MAST. f = (t - t_prev) / span (1 where span <= 0); the velocity v0 + f (v1 - v0)
 * and the rate likewise; out = (wind - vel) @ R, then x -= rate_y h, y += rate_x h. */
static PyObject *relative_air(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "relative_air() takes 11 arguments");
        return NULL;
    }
    double t_prev, span, h, v0[3], v1[3], r0[3], r1[3], R[9];
    if (read_double(args[2], &t_prev) || read_double(args[3], &span) || read_double(args[10], &h) ||
        read_floats(args[4], v0, 3, "v0") || read_floats(args[5], v1, 3, "v1") ||
        read_floats(args[6], r0, 3, "r0") || read_floats(args[7], r1, 3, "r1") ||
        read_rows(args[8], R, "rot_rows"))
        return NULL;
    Py_buffer bo, bt, bw;
    if (get_f64(args[0], &bo, "out", 1, -1, 3) < 0) return NULL;
    Py_ssize_t n = bo.len / 24;
    if (get_f64(args[1], &bt, "t", 0, n, 1) < 0) {
        PyBuffer_Release(&bo);
        return NULL;
    }
    if (get_f64(args[9], &bw, "wind", 0, n, 3) < 0) {
        PyBuffer_Release(&bo);
        PyBuffer_Release(&bt);
        return NULL;
    }
    double *out = bo.buf;
    const double *t = bt.buf, *wind = bw.buf;
    double dv[3], dr[3];
    for (int j = 0; j < 3; j++) {
        dv[j] = v1[j] - v0[j];
        dr[j] = r1[j] - r0[j];
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        double f = span > 0 ? (t[i] - t_prev) / span : 1.0, a[3];
        for (int j = 0; j < 3; j++) a[j] = wind[3 * i + j] - (v0[j] + f * dv[j]);
        for (int j = 0; j < 3; j++) out[3 * i + j] = a[0] * R[j] + a[1] * R[3 + j] + a[2] * R[6 + j];
        out[3 * i + 0] -= (r0[1] + f * dr[1]) * h;
        out[3 * i + 1] += (r0[0] + f * dr[0]) * h;
    }
    PyBuffer_Release(&bo);
    PyBuffer_Release(&bt);
    PyBuffer_Release(&bw);
    Py_RETURN_NONE;
}

/* numpy.interp(x, j * dt for j in range(m), fp) at one point, as numpy 2's arr_interp computes it */
static double interp_grid(double x, const double *fp, Py_ssize_t m, double dt) {
    if (isnan(x)) return x;
    double last = (double)(m - 1) * dt;
    if (x > last) return fp[m - 1];
    if (x < 0.0) return fp[0];
    if (x == last) return fp[m - 1];
    Py_ssize_t j = (Py_ssize_t)(x / dt);
    if (j > m - 2) j = m - 2;
    while (j > 0 && (double)j * dt > x) j--; /* xp[j] <= x < xp[j + 1], as the binary search finds */
    while (j < m - 2 && (double)(j + 1) * dt <= x) j++;
    double xj = (double)j * dt, xj1 = (double)(j + 1) * dt;
    if (xj == x) return fp[j];
    double slope = (fp[j + 1] - fp[j]) / (xj1 - xj);
    double r = slope * (x - xj) + fp[j];
    if (isnan(r)) {
        r = slope * (x - xj1) + fp[j + 1];
        if (isnan(r) && fp[j] == fp[j + 1]) r = fp[j];
    }
    return r;
}

/* steady_wind(out (n, 3), t (n,), speed, top, unit_x, unit_y, turbulence (m,) or None, dt): StepGust's
 * wind at the times t where the mean speed is one number (StepGust.velocities_enu_m_s): the speed plus
 * the turbulence interpolated on its grid, scaled by speed / top, not below 0, along the unit vector. */
static PyObject *steady_wind(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "steady_wind() takes 8 arguments");
        return NULL;
    }
    double speed, top, ux, uy, dt;
    if (read_double(args[2], &speed) || read_double(args[3], &top) || read_double(args[4], &ux) ||
        read_double(args[5], &uy) || read_double(args[7], &dt))
        return NULL;
    Py_buffer bo, bt, bs;
    int turbulent = args[6] != Py_None;
    if (get_f64(args[0], &bo, "out", 1, -1, 3) < 0) return NULL;
    Py_ssize_t n = bo.len / 24;
    if (get_f64(args[1], &bt, "t", 0, n, 1) < 0) {
        PyBuffer_Release(&bo);
        return NULL;
    }
    if (turbulent) {
        if (get_f64(args[6], &bs, "turbulence", 0, -1, 1) < 0) {
            PyBuffer_Release(&bo);
            PyBuffer_Release(&bt);
            return NULL;
        }
        if (bs.len < 16 || !(dt > 0.0)) {
            PyErr_SetString(PyExc_ValueError, "turbulence: at least 2 samples and dt > 0");
            PyBuffer_Release(&bo);
            PyBuffer_Release(&bt);
            PyBuffer_Release(&bs);
            return NULL;
        }
    }
    double *out = bo.buf;
    const double *t = bt.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        double sp = speed;
        if (turbulent) {
            sp = speed + interp_grid(t[i], bs.buf, bs.len / 8, dt) * speed / top;
            sp = sp < 0.0 ? 0.0 : sp; /* np.maximum(., 0): NaN stays NaN */
        }
        out[3 * i] = ux * sp;
        out[3 * i + 1] = uy * sp;
        out[3 * i + 2] = 0.0;
    }
    PyBuffer_Release(&bo);
    PyBuffer_Release(&bt);
    if (turbulent) PyBuffer_Release(&bs);
    Py_RETURN_NONE;
}

#define N_EL 5

/* Mast(consts (7, 5), taps (3 floats), lsb, adc_range): a synthetic MAST's constants and its filter's
 * history. consts rows: azimuth, King's A, B, n, yaw k, pitch h, lee factor. */
typedef struct {
    PyObject_HEAD
    double azimuth[N_EL], king_a[N_EL], king_b[N_EL], king_n[N_EL], yk2[N_EL], ph2[N_EL], lee[N_EL];
    double taps[3], lsb, adc_range;
    int seeded;
    double hist[2][N_EL]; /* the last two static samples, older first */
} Mast;

static int Mast_init(Mast *self, PyObject *args, PyObject *kwds) {
    PyObject *consts, *taps;
    if (!PyArg_ParseTuple(args, "OOdd", &consts, &taps, &self->lsb, &self->adc_range)) return -1;
    if (read_floats(taps, self->taps, 3, "taps") < 0) return -1;
    Py_buffer b;
    if (get_f64(consts, &b, "consts", 0, 7, N_EL) < 0) return -1;
    const double *c = b.buf;
    for (int e = 0; e < N_EL; e++) {
        self->azimuth[e] = c[e];
        self->king_a[e] = c[N_EL + e];
        self->king_b[e] = c[2 * N_EL + e];
        self->king_n[e] = c[3 * N_EL + e];
        self->yk2[e] = c[4 * N_EL + e] * c[4 * N_EL + e];
        self->ph2[e] = c[5 * N_EL + e] * c[5 * N_EL + e];
        self->lee[e] = c[6 * N_EL + e];
    }
    PyBuffer_Release(&b);
    self->seeded = 0;
    return 0;
}

/* volts(out (n, 5), air (n, 3), drift (5 floats), an, drift_scale or None, noise_scale, z): the voltages
 * of consecutive samples of the relative air, and the channels' new drift (returned, 5 floats).
 *
 * z holds the block's standard normal draws, in the order SyntheticMast's numpy path draws its normals:
 * first the drift's five (when drift_scale is not None), then the noise's n x 5, row by row. A normal
 * of scale s is 0.0 + s z, draw for draw (numpy's Generator.normal is loc + scale * standard_normal), so
 * one draw call here gives the numpy path's two, bit for bit. The drift advances once per block:
 * drift' = an drift + (0.0 + drift_scale z). The first sample ever seeds the filter's history
 * (SyntheticMast's first block). */
static PyObject *Mast_volts(Mast *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError,
                        "volts() takes 7 arguments: out, air, drift, an, drift_scale, noise_scale, z");
        return NULL;
    }
    double offset[N_EL], an, drift_scale = 0.0, noise_scale;
    const int drifting = args[4] != Py_None;
    if (read_floats(args[2], offset, N_EL, "drift") < 0 || read_double(args[3], &an) ||
        (drifting && read_double(args[4], &drift_scale)) || read_double(args[5], &noise_scale))
        return NULL;
    Py_buffer bo, ba, bn;
    if (get_f64(args[0], &bo, "out", 1, -1, N_EL) < 0) return NULL;
    Py_ssize_t n = bo.len / (8 * N_EL);
    if (get_f64(args[1], &ba, "air", 0, n, 3) < 0) {
        PyBuffer_Release(&bo);
        return NULL;
    }
    if (get_f64(args[6], &bn, "z", 0, N_EL * (n + drifting), 1) < 0) {
        PyBuffer_Release(&bo);
        PyBuffer_Release(&ba);
        return NULL;
    }
    const double *z = bn.buf;
    if (drifting) {
        for (int e = 0; e < N_EL; e++) offset[e] = an * offset[e] + (0.0 + drift_scale * z[e]);
        z += N_EL;
    }
    double *out = bo.buf;
    const double *air = ba.buf;
    const double lsb = self->lsb, adc_range = self->adc_range, top = adc_range - lsb;
    const double *taps = self->taps;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double ax = air[3 * i], ay = air[3 * i + 1], az = air[3 * i + 2];
        const double u = hypot(ax, ay), angle = atan2(ay, ax), uz2 = az * az;
        double stat[N_EL];
        for (int e = 0; e < N_EL; e++) {
            /* mast_model.effective_speed, lee_weight and element_volts */
            double cs = cos(angle + M_PI - self->azimuth[e]);
            double s2 = 1.0 - cs * cs;
            double lee = self->lee[e];
            double w = lee + (1.0 - lee) * (0.5 * (1.0 + tanh(cs / 0.15)));
            double ueff2 = u * u * (w * cs * cs + self->yk2[e] * s2) + self->ph2[e] * uz2;
            double ueff = sqrt(ueff2 < 0.0 ? 0.0 : ueff2); /* np.maximum: NaN stays NaN */
            stat[e] = sqrt(self->king_a[e] + self->king_b[e] * pow(ueff, self->king_n[e]));
        }
        if (!self->seeded) {
            for (int e = 0; e < N_EL; e++) self->hist[0][e] = self->hist[1][e] = stat[e];
            self->seeded = 1;
        }
        for (int e = 0; e < N_EL; e++) {
            /* the 570 Hz response (3 taps over this and the two earlier static samples) */
            double filtered = taps[0] * stat[e] + taps[1] * self->hist[1][e] + taps[2] * self->hist[0][e];
            self->hist[0][e] = self->hist[1][e];
            self->hist[1][e] = stat[e];
            double v = filtered + offset[e] + (0.0 + noise_scale * z[N_EL * i + e]);
            v = nearbyint(v / lsb) * lsb;
            v = v < -adc_range ? -adc_range : v; /* the rails, NaN kept as numpy's */
            out[N_EL * i + e] = v > top ? top : v;
        }
    }
    PyBuffer_Release(&bo);
    PyBuffer_Release(&ba);
    PyBuffer_Release(&bn);
    return Py_BuildValue("(ddddd)", offset[0], offset[1], offset[2], offset[3], offset[4]);
}

/* history: ((older five), (newer five)) static samples, or None before the first sample */
static PyObject *Mast_history(Mast *self, void *closure) {
    if (!self->seeded) Py_RETURN_NONE;
    PyObject *rows[2];
    for (int r = 0; r < 2; r++) {
        const double *h = self->hist[r];
        rows[r] = Py_BuildValue("(ddddd)", h[0], h[1], h[2], h[3], h[4]);
        if (rows[r] == NULL) {
            if (r) Py_DECREF(rows[0]);
            return NULL;
        }
    }
    return Py_BuildValue("(NN)", rows[0], rows[1]);
}

static PyMethodDef Mast_methods[] = {
    {"volts", (PyCFunction)(void (*)(void))Mast_volts, METH_FASTCALL,
     "volts(out, air, drift, an, drift_scale, noise_scale, z) -> new drift: a block's voltages."},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Mast_getset[] = {
    {"history", (getter)Mast_history, NULL, "The filter's last two static samples, or None.", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject MastType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "sim._sim_kernel.Mast",
    .tp_basicsize = sizeof(Mast),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Mast_init,
    .tp_methods = Mast_methods,
    .tp_getset = Mast_getset,
    .tp_doc = "A synthetic MAST unit's constants and filter state (sim/mast.py SyntheticMast).",
};

static PyMethodDef methods[] = {
    {"relative_air", (PyCFunction)(void (*)(void))relative_air, METH_FASTCALL,
     "The air relative to the MAST, body frame, at each sample (SimDaq.read_new)."},
    {"steady_wind", (PyCFunction)(void (*)(void))steady_wind, METH_FASTCALL,
     "StepGust's wind at many times within one steady phase (StepGust.velocities_enu_m_s)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_sim_kernel",
                                    "The simulator's compiled kernels (see the C source's comment).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__sim_kernel(void) {
    MIX = 1.0 / sqrt(2.0);
    const double roll[4] = {-MIX, MIX, MIX, -MIX}, pitch[4] = {MIX, -MIX, MIX, -MIX};
    memcpy(ROLL, roll, sizeof ROLL);
    memcpy(PITCH, pitch, sizeof PITCH);
    if (PyType_Ready(&OnboardType) < 0 || PyType_Ready(&MastType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    Py_INCREF(&OnboardType);
    if (PyModule_AddObject(m, "Onboard", (PyObject *)&OnboardType) < 0) {
        Py_DECREF(&OnboardType);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&MastType);
    if (PyModule_AddObject(m, "Mast", (PyObject *)&MastType) < 0) {
        Py_DECREF(&MastType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
