/* plantcore.c: the plant's one C core (see plantcore.h). Equations and frames: plant/world.py (point
 * agents, eqs. 3, 4, 7, 8), plant/contact.py (the laws), plant/flight.py (the quadrotor's flight
 * controller and rotors), plant/quadrotor.py (its bodies and forces); plant/reference.py is the same
 * in numpy, operation for operation where the tests hold the two to the same bits.
 *
 * Sums run left to right; a sum over agents starts from +0.0 (it matters only for -0.0).
 */
#include "plantcore.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define STATE 13 /* doubles per body: position 3, quaternion 4, velocity 3, angular velocity 3 */

/* ------------------------------------------------------------------ Bullet's functions, by name */
#define PLANTCORE_B3_NAME(ret, name, args) #name,
PLANTCORE_EXPORT const char *const plantcore_b3_names[] = {PLANTCORE_B3_FUNCTIONS(PLANTCORE_B3_NAME) NULL};

static plantcore_b3 B3;
static int bound;

PLANTCORE_EXPORT int plantcore_bind(void *const *addresses)
{
    void **slot = (void **)&B3;
    const int count = (int)(sizeof B3 / sizeof(void *));
    for (int i = 0; i < count; i++)
        if (addresses[i] == NULL)
            return i + 1;
    memcpy(slot, addresses, sizeof B3);
    bound = 1;
    return 0;
}

PLANTCORE_EXPORT const plantcore_b3 *plantcore_api(void) { return bound ? &B3 : NULL; }

/* ------------------------------------------------------------------ MuJoCo's functions, by name */
PLANTCORE_EXPORT const char *const plantcore_mj_names[] = {PLANTCORE_MJ_FUNCTIONS(PLANTCORE_B3_NAME) NULL};

static plantcore_mj MJ;
static int mj_bound;

PLANTCORE_EXPORT int plantcore_bind_mujoco(void *const *addresses)
{
    const int count = (int)(sizeof MJ / sizeof(void *));
    for (int i = 0; i < count; i++)
        if (addresses[i] == NULL)
            return i + 1;
    memcpy((void **)&MJ, addresses, sizeof MJ);
    mj_bound = 1;
    return 0;
}

/* ------------------------------------------------------------------ the parameters' layout */
PLANTCORE_EXPORT const char *const plantcore_law_names[] = {"linear", "quartic", "tether", NULL};
PLANTCORE_EXPORT const char *const plantcore_vehicle_names[] = {"point", "quadrotor", NULL};
PLANTCORE_EXPORT const char *const plantcore_engine_names[] = {"pybullet", "mujoco", NULL};

#define FIELD(name, kind, count) {#name, kind, count, offsetof(plantcore_params, name)}
PLANTCORE_EXPORT const plantcore_field plantcore_params_fields[] = {
    FIELD(n, 'i', 1), FIELD(vehicle, 'i', 1), FIELD(law, 'i', 1), FIELD(planar, 'i', 1),
    FIELD(free_payload, 'i', 1), FIELD(has_lag, 'i', 1), FIELD(ground, 'i', 1),
    FIELD(gravity, 'd', 1), FIELD(dt, 'd', 1), FIELD(max_velocity, 'd', 1), FIELD(stiffness, 'd', 1),
    FIELD(rest_length, 'd', 1), FIELD(damping, 'd', 1), FIELD(F_d, 'd', 3), FIELD(ground_height, 'd', 1),
    FIELD(ground_omega, 'd', 1), FIELD(payload_mass, 'd', 1), FIELD(payload_inertia, 'd', 3),
    FIELD(quad_inertia, 'd', 3), FIELD(k_f, 'd', 1), FIELD(lag, 'd', 1), FIELD(A, 'd', 16),
    FIELD(A_inv, 'd', 16), FIELD(neg_k_R, 'd', 3), FIELD(k_W, 'd', 3), FIELD(w_lo, 'd', 1),
    FIELD(w_hi, 'd', 1), FIELD(d, 'd', 3), FIELD(mass, 'p', 1), FIELD(x0, 'p', 1), FIELD(r, 'p', 1),
    FIELD(C, 'p', 1), FIELD(b2c, 'p', 1), FIELD(omega0, 'p', 1), FIELD(thrust0, 'p', 1),
    FIELD(engine, 'i', 1), FIELD(mjb, 'p', 1), FIELD(mjb_size, 'i', 1), FIELD(mj_qpos, 'i', 1),
    FIELD(mj_qvel, 'i', 1), FIELD(mj_qfrc, 'i', 1), FIELD(mj_xfrc, 'i', 1),
    {NULL, 0, 0, 0}};

PLANTCORE_EXPORT size_t plantcore_params_size(void) { return sizeof(plantcore_params); }
PLANTCORE_EXPORT int plantcore_abi(void) { return PLANTCORE_ABI; }

/* ------------------------------------------------------------------ the instance */
struct plantcore {
    plantcore_params p;       /* the arrays below are the core's own copies */
    double *mass, *r, *C, *b2c; /* mass: n + 1 (the payload's last, changed by plantcore_set_mass) */
    double wind[3];
    b3PhysicsClientHandle client;
    int *bodies;              /* n + 1: agents, then the payload */
    double *state, *R, *W, *qa, *pa, *z, *zdot, *f, *sensors, *F, *omega, *thrust, *sat, *sat_count, *out;
    double ground[2];         /* lowest altitude, m; body-substeps in contact */
    int n_sensors;
    char error[160];
    /* MuJoCo: model, data, per body whether it has a free joint and where its coordinates start in qpos and
     * qvel; qx: [qpos nq, qvel nv] as mj_getState gives them; applied: [qfrc_applied nv, xfrc_applied 6 nbody] */
    mjModel_ *mjm;
    mjData_ *mjd;
    int *free, *qadr, *vadr, nq, nv, nbody;
    double *qx, *applied;
};

static void fail(plantcore *c, const char *what)
{
    snprintf(c->error, sizeof c->error, "%s", what);
}

PLANTCORE_EXPORT const char *plantcore_error(const plantcore *c) { return c->error; }
PLANTCORE_EXPORT b3PhysicsClientHandle plantcore_client(const plantcore *c) { return c->client; }
PLANTCORE_EXPORT const int *plantcore_bodies(const plantcore *c) { return c->bodies; }

static b3SharedMemoryStatusHandle submit(plantcore *c, b3SharedMemoryCommandHandle cmd)
{
    return B3.b3SubmitClientCommandAndWaitStatus(c->client, cmd);
}

/* ------------------------------------------------------------------ reading the state */
/* One actual-state request per body (what pybullet's getBasePositionAndOrientation and getBaseVelocity
 * each make): q = position 3, quaternion 4; qdot = velocity 3, world angular velocity 3. */
static int read_mujoco(plantcore *c);

static int read_state(plantcore *c)
{
    const int n = c->p.n;
    if (c->p.engine == PLANTCORE_MUJOCO)
        return read_mujoco(c);
    for (int b = 0; b <= n; b++) {
        const double *q = NULL, *qdot = NULL;
        b3SharedMemoryStatusHandle st = submit(c, B3.b3RequestActualStateCommandInit(c->client, c->bodies[b]));
        if (B3.b3GetStatusType(st) != PLANTCORE_ACTUAL_STATE_COMPLETED)
            return fail(c, "Bullet did not return a body's state"), -1;
        B3.b3GetStatusActualState(st, NULL, NULL, NULL, NULL, &q, &qdot, NULL);
        if (q == NULL || qdot == NULL)
            return fail(c, "Bullet returned a body's state without its coordinates"), -1;
        double *s = c->state + STATE * b;
        for (int j = 0; j < 7; j++)
            s[j] = q[j];
        for (int j = 0; j < 6; j++)
            s[7 + j] = qdot[j];
        if (s[2] < c->ground[0])
            c->ground[0] = s[2];
    }
    return 0;
}

/* ------------------------------------------------------------------ MuJoCo's state (plant/mujoco_world.py) */
/* R(q) v for a unit quaternion q = (w, x, y, z): mujoco_world._rotate, operation for operation. */
static void rotate_wxyz(const double q[4], const double v[3], double out[3])
{
    const double w = q[0], x = q[1], y = q[2], z = q[3], a = v[0], b = v[1], cc = v[2];
    out[0] = (1.0 - 2.0 * (y * y + z * z)) * a + 2.0 * (x * y - z * w) * b + 2.0 * (x * z + y * w) * cc;
    out[1] = 2.0 * (x * y + z * w) * a + (1.0 - 2.0 * (x * x + z * z)) * b + 2.0 * (y * z - x * w) * cc;
    out[2] = 2.0 * (x * z - y * w) * a + 2.0 * (y * z + x * w) * b + (1.0 - 2.0 * (x * x + y * y)) * cc;
}

/* qpos and qvel into the state in Bullet's conventions: a free joint's quaternion (w, x, y, z) as (x, y, z, w),
 * its body angular velocity as the world one R w_body; a slide body level and not turning. */
static int read_mujoco(plantcore *c)
{
    const int n = c->p.n;
    MJ.mj_getState(c->mjm, c->mjd, c->qx, c->p.mj_qpos | c->p.mj_qvel);
    for (int b = 0; b <= n; b++) {
        const double *q = c->qx + c->qadr[b], *v = c->qx + c->nq + c->vadr[b];
        double *s = c->state + STATE * b;
        for (int j = 0; j < 3; j++)
            s[j] = q[j], s[7 + j] = v[j];
        if (c->free[b]) {
            s[3] = q[4], s[4] = q[5], s[5] = q[6], s[6] = q[3];
            rotate_wxyz(q + 3, v + 3, s + 10);
        } else {
            s[3] = 0.0, s[4] = 0.0, s[5] = 0.0, s[6] = 1.0;
            s[10] = 0.0, s[11] = 0.0, s[12] = 0.0;
        }
        if (s[2] < c->ground[0])
            c->ground[0] = s[2];
    }
    return 0;
}

/* The forces and torques of out (world frame, at the centres of mass) on the bodies, and one mj_step: a free
 * body's in xfrc_applied (its row b + 1, after the world body), a slide body's force on its joints
 * (qfrc_applied). Every other entry stays 0. */
static void step_mujoco(plantcore *c)
{
    double *qfrc = c->applied, *xfrc = c->applied + c->nv;
    for (int b = 0; b <= c->p.n; b++) {
        const double *o = c->out + 6 * b;
        if (c->free[b])
            for (int j = 0; j < 6; j++)
                xfrc[6 * (b + 1) + j] = o[j];
        else
            for (int j = 0; j < 3; j++)
                qfrc[c->vadr[b] + j] = o[j];
    }
    MJ.mj_setState(c->mjm, c->mjd, c->applied, c->p.mj_qfrc | c->p.mj_xfrc);
    MJ.mj_step(c->mjm, c->mjd);
}

/* ------------------------------------------------------------------ the contact laws (plant/contact.py) */
/* f = grad P(z) (eq. 4), with the deflection rate zd for the damped law. */
static void contact_force(const plantcore_params *p, const double z[3], const double zd[3], double f[3])
{
    const double zx = z[0], zy = z[1], zz = z[2];
    switch (p->law) {
    case PLANTCORE_LINEAR: /* P = (k/2) |z|^2 */
        f[0] = p->stiffness * zx, f[1] = p->stiffness * zy, f[2] = p->stiffness * zz;
        break;
    case PLANTCORE_QUARTIC: { /* P = b |z|^4: f = (4 b |z|^2) z */
        const double s = (4.0 * p->stiffness) * (zx * zx + zy * zy + zz * zz);
        f[0] = s * zx, f[1] = s * zy, f[2] = s * zz;
        break;
    }
    default: { /* tether: T = k (|z| - L) + c d|z|/dt, pulling only when taut */
        const double s = sqrt(zx * zx + zy * zy + zz * zz);
        f[0] = f[1] = f[2] = 0.0;
        if (s > p->rest_length) {
            const double T = p->stiffness * (s - p->rest_length) + p->damping * ((zx * zd[0] + zy * zd[1] + zz * zd[2]) / s);
            if (T > 0.0) {
                const double q = T / s;
                f[0] = q * zx, f[1] = q * zy, f[2] = q * zz;
            }
        }
    }
    }
}

PLANTCORE_EXPORT void plantcore_contact_forces(const plantcore_params *p, int count, const double *z,
                                               const double *zd, double *f)
{
    for (int i = 0; i < count; i++)
        contact_force(p, z + 3 * i, zd + 3 * i, f + 3 * i);
}

static void cross3(const double a[3], const double b[3], double out[3])
{
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

/* R (row-major) of a Bullet quaternion (x, y, z, w). */
static void rotation(const double q[4], double R[9])
{
    const double x = q[0], y = q[1], z = q[2], w = q[3];
    R[0] = 1.0 - 2.0 * (y * y + z * z);
    R[1] = 2.0 * (x * y - z * w);
    R[2] = 2.0 * (x * z + y * w);
    R[3] = 2.0 * (x * y + z * w);
    R[4] = 1.0 - 2.0 * (x * x + z * z);
    R[5] = 2.0 * (y * z - x * w);
    R[6] = 2.0 * (x * z - y * w);
    R[7] = 2.0 * (y * z + x * w);
    R[8] = 1.0 - 2.0 * (x * x + y * y);
}

/* Point agents: z_i = x_i - (x_c + r_i) (eq. 3), zdot_i = xdot_i - xdot_c (eq. 30). */
static void observe_point(plantcore *c)
{
    const plantcore_params *p = &c->p;
    const double *sc = c->state + STATE * p->n;
    for (int i = 0; i < p->n; i++) {
        const double *s = c->state + STATE * i, *r = c->r + 3 * i;
        double *z = c->z + 3 * i, *zd = c->zdot + 3 * i;
        z[0] = s[0] - (sc[0] + r[0]), z[1] = s[1] - (sc[1] + r[1]), z[2] = s[2] - (sc[2] + r[2]);
        if (p->planar)
            z[2] = z[2] * 0.0;
        if (p->law == PLANTCORE_TETHER)
            for (int j = 0; j < 3; j++)
                zd[j] = s[7 + j] - sc[7 + j];
        contact_force(p, z, zd, c->f + 3 * i);
    }
}

/* Quadrotors: rotations, body rates, attachment points x_i + R_i d and x_c + r_i (x_c + R_c r_i when the
 * payload turns), z_i (eq. 3), their rates (the points' velocities v + w x lever), f_i (eq. 4). */
static void observe_quadrotor(plantcore *c)
{
    const plantcore_params *p = &c->p;
    const int n = p->n;
    const double *sc = c->state + STATE * n, *Rc = c->R + 9 * n;
    for (int b = 0; b <= n; b++)
        rotation(c->state + STATE * b + 3, c->R + 9 * b);
    for (int i = 0; i < n; i++) {
        const double *s = c->state + STATE * i, *Ri = c->R + 9 * i, *w = s + 10, *ri = c->r + 3 * i;
        double *Wi = c->W + 3 * i, *qi = c->qa + 3 * i, *pi = c->pa + 3 * i, *zi = c->z + 3 * i;
        for (int k = 0; k < 3; k++) /* R^T w: body angular velocity */
            Wi[k] = Ri[k] * w[0] + Ri[3 + k] * w[1] + Ri[6 + k] * w[2];
        for (int j = 0; j < 3; j++) /* x_i + R_i d */
            qi[j] = s[j] + (Ri[3 * j] * p->d[0] + Ri[3 * j + 1] * p->d[1] + Ri[3 * j + 2] * p->d[2]);
        for (int j = 0; j < 3; j++) {
            const double rj = p->free_payload ? ri[0] * Rc[3 * j] + ri[1] * Rc[3 * j + 1] + ri[2] * Rc[3 * j + 2]
                                              : ri[j];
            pi[j] = sc[j] + rj;
        }
        for (int j = 0; j < 3; j++)
            zi[j] = qi[j] - pi[j];
        double *zd = c->zdot + 3 * i;
        if (p->law == PLANTCORE_TETHER) {
            double lever[3], wl[3], qd[3], ad[3];
            for (int j = 0; j < 3; j++)
                lever[j] = qi[j] - s[j];
            cross3(w, lever, wl);
            for (int j = 0; j < 3; j++)
                qd[j] = s[7 + j] + wl[j];
            if (p->free_payload) {
                double m[3], um[3];
                for (int j = 0; j < 3; j++)
                    m[j] = pi[j] - sc[j];
                cross3(sc + 10, m, um);
                for (int j = 0; j < 3; j++)
                    ad[j] = sc[7 + j] + um[j];
            } else {
                for (int j = 0; j < 3; j++)
                    ad[j] = sc[7 + j];
            }
            for (int j = 0; j < 3; j++)
                zd[j] = qd[j] - ad[j];
        }
        contact_force(p, zi, zd, c->f + 3 * i);
    }
}

/* The state just read into z, f and the measurements: per agent x_i, xdot_i, f_i, then xdot_c; for
 * quadrotors then per agent the applied force (k_f sum_j omega_j^2) R_i e3. */
static void observe(plantcore *c)
{
    const int n = c->p.n;
    if (c->p.vehicle == PLANTCORE_POINT)
        observe_point(c);
    else
        observe_quadrotor(c);
    double *m = c->sensors;
    for (int i = 0; i < n; i++)
        for (int j = 0; j < 3; j++) {
            m[9 * i + j] = c->state[STATE * i + j];
            m[9 * i + 3 + j] = c->state[STATE * i + 7 + j];
            m[9 * i + 6 + j] = c->f[3 * i + j];
        }
    for (int j = 0; j < 3; j++)
        m[9 * n + j] = c->state[STATE * n + 7 + j];
    if (c->p.vehicle == PLANTCORE_QUADROTOR)
        for (int i = 0; i < n; i++) {
            const double *om = c->omega + 4 * i, *Ri = c->R + 9 * i;
            const double T = c->p.k_f * (((om[0] * om[0] + om[1] * om[1]) + om[2] * om[2]) + om[3] * om[3]);
            for (int j = 0; j < 3; j++)
                m[9 * n + 3 + 3 * i + j] = T * Ri[3 * j + 2];
        }
}

/* ------------------------------------------------------------------ the forces */
/* Point agents: F_i - f_i - C_i |v_i| v_i on agent i (eq. 8 less gravity, which Bullet applies; v air-relative),
 * sum_i f_i - F_d on the payload (eq. 7 less gravity). out: force 3, torque 3 per body. */
static void point_forces(plantcore *c)
{
    const plantcore_params *p = &c->p;
    const int n = p->n;
    double sx = 0.0, sy = 0.0, sz = 0.0;
    for (int i = 0; i < n; i++) {
        const double *Fi = c->F + 3 * i, *fi = c->f + 3 * i, *v = c->state + STATE * i + 7, *C = c->C + 3 * i;
        double Fz = Fi[2];
        double vx = v[0] - c->wind[0], vy = v[1] - c->wind[1], vz = v[2] - c->wind[2];
        if (p->planar) /* F *= (1, 1, 0), v *= (1, 1, 0) */
            Fz = Fz * 0.0, vz = vz * 0.0;
        const double a = sqrt(vx * vx + vy * vy + vz * vz); /* |v| */
        double *o = c->out + 6 * i;
        o[0] = Fi[0] - fi[0] - C[0] * a * vx;
        o[1] = Fi[1] - fi[1] - C[1] * a * vy;
        o[2] = Fz - fi[2] - C[2] * a * vz;
        sx += fi[0];
        sy += fi[1];
        sz += fi[2];
    }
    double *o = c->out + 6 * n;
    o[0] = sx - p->F_d[0];
    o[1] = sy - p->F_d[1];
    o[2] = p->planar ? (sz - p->F_d[2]) * 0.0 : sz - p->F_d[2];
}

/* Desired attitude's columns b1, b2, b3 (b3 along F, heading b2c held): flight.desired_attitude. */
static void desired_attitude(const double F[3], const double b2c[3], double b1[3], double b2[3], double b3[3])
{
    const double nF = sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2]);
    if (nF > 1e-9) {
        for (int j = 0; j < 3; j++)
            b3[j] = F[j] / nF;
    } else {
        b3[0] = 0.0, b3[1] = 0.0, b3[2] = 1.0;
    }
    double cb[3];
    cross3(b2c, b3, cb);
    const double nc = sqrt(cb[0] * cb[0] + cb[1] * cb[1] + cb[2] * cb[2]);
    const double div = nc > 1e-12 ? nc : 1.0;
    for (int j = 0; j < 3; j++)
        b1[j] = cb[j] / div;
    cross3(b3, b1, b2);
}

/* E_ik = sum_j (R_d)_ji R_jk, with column i of R_d the vector bi. */
static double e_entry(const double bi[3], const double *R, int k)
{
    return bi[0] * R[k] + bi[1] * R[3 + k] + bi[2] * R[6 + k];
}

/* Squared rotor speeds w[4] for thrust T and body torque M: FlightController.mix. 1 if saturated. */
static int mix(const plantcore_params *p, double T, const double M[3], double w[4])
{
    const double lo = p->w_lo, hi = p->w_hi;
    double d[4];
    for (int j = 0; j < 4; j++)
        d[j] = M[0] * p->A_inv[4 * j + 1] + M[1] * p->A_inv[4 * j + 2] + M[2] * p->A_inv[4 * j + 3];
    double dmax = d[0], dmin = d[0];
    for (int j = 1; j < 4; j++) {
        if (d[j] > dmax) dmax = d[j];
        if (d[j] < dmin) dmin = d[j];
    }
    const double spread = dmax - dmin;
    const int too_wide = spread > hi - lo;
    if (too_wide) { /* the moments scaled down together, which keeps their proportions */
        const double s = (hi - lo) / spread;
        for (int j = 0; j < 4; j++)
            d[j] = d[j] * s;
        dmax = d[0], dmin = d[0];
        for (int j = 1; j < 4; j++) {
            if (d[j] > dmax) dmax = d[j];
            if (d[j] < dmin) dmin = d[j];
        }
    }
    const double col = T * p->A_inv[0]; /* collective */
    const double c_lo = lo - dmin, c_hi = hi - dmax;
    double c_sat = col > c_lo ? col : c_lo; /* numpy's clip: min(max(c, lo), hi) */
    c_sat = c_sat < c_hi ? c_sat : c_hi;
    for (int j = 0; j < 4; j++) {
        double v = c_sat + d[j];
        v = v > lo ? v : lo;
        w[j] = v < hi ? v : hi;
    }
    return too_wide || c_sat != col;
}

/* Quadrotors: per agent the flight controller (attitude loop of Lee, Leok, McClamroch 2010; mixer with
 * saturation), the rotor lag and wrench, then the force (rotors along R e3, -f_i, drag) and torque
 * (R M + lever x -f_i); the payload's sum_i f_i - F_d and, when it turns, sum_i (p_i - x_c) x f_i.
 * Returns the number of saturated mixers. */
static int quadrotor_forces(plantcore *c)
{
    const plantcore_params *p = &c->p;
    const int n = p->n;
    const double *sc = c->state + STATE * n;
    double sum_f[3] = {0.0, 0.0, 0.0}, tau_c[3] = {0.0, 0.0, 0.0};
    int n_sat = 0;
    for (int i = 0; i < n; i++) {
        const double *s = c->state + STATE * i, *Ri = c->R + 9 * i, *Wi = c->W + 3 * i, *Fi = c->F + 3 * i;
        const double *fi = c->f + 3 * i, *Ci = c->C + 3 * i;
        double *om = c->omega + 4 * i, *o = c->out + 6 * i;
        double b1[3], b2[3], b3[3];
        desired_attitude(Fi, c->b2c + 3 * i, b1, b2, b3);
        const double e_R[3] = {
            0.5 * (e_entry(b3, Ri, 1) - e_entry(b2, Ri, 2)),
            0.5 * (e_entry(b1, Ri, 2) - e_entry(b3, Ri, 0)),
            0.5 * (e_entry(b2, Ri, 0) - e_entry(b1, Ri, 1)),
        };
        double JW[3], WxJW[3], M[3];
        for (int k = 0; k < 3; k++)
            JW[k] = p->quad_inertia[k] * Wi[k];
        cross3(Wi, JW, WxJW);
        for (int k = 0; k < 3; k++)
            M[k] = p->neg_k_R[k] * e_R[k] - p->k_W[k] * Wi[k] + WxJW[k];
        const double T_cmd = Fi[0] * Ri[2] + Fi[1] * Ri[5] + Fi[2] * Ri[8]; /* F . R e3 */
        double w[4];
        const int sat = mix(p, T_cmd, M, w);
        c->sat[i] = sat;
        n_sat += sat;
        for (int j = 0; j < 4; j++) { /* first-order lag towards the commanded speeds */
            const double oc = sqrt(w[j]);
            om[j] = p->has_lag ? oc + (om[j] - oc) * p->lag : oc;
        }
        double w2[4], tm[4];
        for (int j = 0; j < 4; j++)
            w2[j] = om[j] * om[j];
        for (int j = 0; j < 4; j++)
            tm[j] = w2[0] * p->A[4 * j] + w2[1] * p->A[4 * j + 1] + w2[2] * p->A[4 * j + 2] + w2[3] * p->A[4 * j + 3];
        const double T = tm[0];
        c->thrust[i] = T;
        double v[3];
        for (int j = 0; j < 3; j++)
            v[j] = s[7 + j] - c->wind[j];
        const double nv = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
        for (int j = 0; j < 3; j++)
            o[j] = T * Ri[3 * j + 2] - fi[j] - Ci[j] * nv * v[j];
        double arm[3], nf[3], t[3];
        for (int j = 0; j < 3; j++) {
            arm[j] = c->qa[3 * i + j] - s[j];
            nf[j] = -fi[j];
        }
        cross3(arm, nf, t);
        for (int j = 0; j < 3; j++)
            o[3 + j] = (Ri[3 * j] * tm[1] + Ri[3 * j + 1] * tm[2]) + Ri[3 * j + 2] * tm[3] + t[j];
        for (int j = 0; j < 3; j++)
            sum_f[j] += fi[j];
        if (p->free_payload) {
            double ra[3], tc[3];
            for (int j = 0; j < 3; j++)
                ra[j] = c->pa[3 * i + j] - sc[j];
            cross3(ra, fi, tc);
            for (int j = 0; j < 3; j++)
                tau_c[j] += tc[j];
        }
    }
    double *o = c->out + 6 * n;
    for (int j = 0; j < 3; j++) {
        o[j] = sum_f[j] - p->F_d[j];
        o[3 + j] = tau_c[j];
    }
    return n_sat;
}

/* The ground: below ground_height a body's centre feels m (omega^2 (h - z) - 2 omega zdot) along +z when that
 * pushes (a critically damped one-sided penalty; nothing at all above the ground). */
static void ground_forces(plantcore *c)
{
    const double h = c->p.ground_height, w = c->p.ground_omega;
    for (int b = 0; b <= c->p.n; b++) {
        const double *s = c->state + STATE * b;
        if (s[2] < h) {
            const double push = c->mass[b] * (w * w * (h - s[2]) - 2.0 * w * s[9]);
            if (push > 0.0) {
                c->out[6 * b + 2] = c->out[6 * b + 2] + push;
                c->ground[1] += 1.0;
            }
        }
    }
}

/* One command per force or torque, as pybullet's applyExternalForce and applyExternalTorque send them
 * (Bullet stores the k-th force of a command at [k, k+2] and reads it at [3k, 3k+2]: one each). */
static void apply_force(plantcore *c, int b)
{
    b3SharedMemoryCommandHandle cmd = B3.b3ApplyExternalForceCommandInit(c->client);
    B3.b3ApplyExternalForce(cmd, c->bodies[b], -1, c->out + 6 * b, c->state + STATE * b, PLANTCORE_WORLD_FRAME);
    submit(c, cmd);
}

static void apply_torque(plantcore *c, int b)
{
    b3SharedMemoryCommandHandle cmd = B3.b3ApplyExternalForceCommandInit(c->client);
    B3.b3ApplyExternalTorque(cmd, c->bodies[b], -1, c->out + 6 * b + 3, PLANTCORE_WORLD_FRAME);
    submit(c, cmd);
}

PLANTCORE_EXPORT int plantcore_advance(plantcore *c, int substeps)
{
    const int n = c->p.n, quad = c->p.vehicle == PLANTCORE_QUADROTOR;
    int saturated = 0;
    for (int i = 0; i < n; i++)
        c->sat_count[i] = 0.0;
    const int mujoco = c->p.engine == PLANTCORE_MUJOCO;
    for (int s = 0; s < substeps; s++) {
        if (mujoco ? c->mjd == NULL : c->client == NULL || !B3.b3CanSubmitCommand(c->client))
            return fail(c, "the plant's engine takes no commands"), -1;
        int n_sat = 0;
        if (quad)
            n_sat = quadrotor_forces(c);
        else
            point_forces(c);
        if (c->p.ground)
            ground_forces(c);
        if (n_sat)
            for (int i = 0; i < n; i++)
                c->sat_count[i] += c->sat[i];
        saturated += n_sat;
        if (mujoco) {
            step_mujoco(c);
        } else {
            for (int b = 0; b < n; b++) {
                apply_force(c, b);
                if (quad)
                    apply_torque(c, b);
            }
            apply_force(c, n);
            if (quad && c->p.free_payload)
                apply_torque(c, n);
            if (B3.b3GetStatusType(submit(c, B3.b3InitStepSimulationCommand(c->client))) != PLANTCORE_STEP_COMPLETED)
                return fail(c, "Bullet's step failed"), -1;
        }
        if (read_state(c))
            return -1;
        observe(c);
    }
    return saturated;
}

/* ------------------------------------------------------------------ construction */
static int make_body(plantcore *c, double mass, const double pos[3], const double *inertia)
{
    static const double orn[4] = {0.0, 0.0, 0.0, 1.0}, zero[3] = {0.0, 0.0, 0.0};
    b3SharedMemoryCommandHandle cmd = B3.b3CreateMultiBodyCommandInit(c->client);
    B3.b3CreateMultiBodyBase(cmd, mass, -1, -1, pos, orn, zero, orn);
    b3SharedMemoryStatusHandle st = submit(c, cmd);
    if (B3.b3GetStatusType(st) != PLANTCORE_MULTI_BODY_COMPLETED)
        return -1;
    const int body = B3.b3GetStatusBodyIndex(st);
    /* pybullet's changeDynamics(linearDamping=0, angularDamping=0, maxJointVelocity, localInertiaDiagonal) */
    cmd = B3.b3InitChangeDynamicsInfo(c->client);
    if (inertia != NULL)
        B3.b3ChangeDynamicsInfoSetLocalInertiaDiagonal(cmd, body, -1, inertia);
    B3.b3ChangeDynamicsInfoSetLinearDamping(cmd, body, 0.0);
    B3.b3ChangeDynamicsInfoSetAngularDamping(cmd, body, 0.0);
    B3.b3ChangeDynamicsInfoSetMaxJointVelocity(cmd, body, c->p.max_velocity);
    submit(c, cmd);
    return body;
}

static double *take(double **next, int count)
{
    double *at = *next;
    *next += count;
    return at;
}

/* The MuJoCo model of the caller's MJB bytes and its data, checked against the bodies this core expects, at
 * the start positions (a free body level: the identity quaternion) and at rest, as plant/mujoco_world.py's
 * MuJoCoCore sets them. 0, or -1 with the reason in why. */
static int start_mujoco(plantcore *c, char *why, int why_size)
{
    const plantcore_params *p = &c->p;
    const int n = p->n, quad = p->vehicle == PLANTCORE_QUADROTOR;
    c->free = calloc(3 * ((size_t)n + 1), sizeof(int));
    if (c->free == NULL)
        return snprintf(why, why_size, "out of memory"), -1;
    c->qadr = c->free + n + 1, c->vadr = c->qadr + n + 1;
    int qa = 0, va = 0;
    for (int b = 0; b <= n; b++) {
        c->free[b] = quad && (b < n || p->free_payload);
        c->qadr[b] = qa, c->vadr[b] = va;
        qa += c->free[b] ? 7 : 3, va += c->free[b] ? 6 : 3;
    }
    c->nq = qa, c->nv = va, c->nbody = n + 2; /* the world body, then the agents and the payload */
    if (p->mjb == NULL || p->mjb_size <= 0)
        return snprintf(why, why_size, "no MuJoCo model was given"), -1;
    if ((c->mjm = MJ.mj_loadModelBuffer(p->mjb, p->mjb_size)) == NULL)
        return snprintf(why, why_size, "MuJoCo did not load the model's MJB bytes"), -1;
    if (MJ.mj_stateSize(c->mjm, p->mj_qpos) != c->nq || MJ.mj_stateSize(c->mjm, p->mj_qvel) != c->nv ||
        MJ.mj_stateSize(c->mjm, p->mj_qfrc) != c->nv || MJ.mj_stateSize(c->mjm, p->mj_xfrc) != 6 * c->nbody)
        return snprintf(why, why_size, "the MuJoCo model does not have the plant's bodies"), -1;
    if ((c->mjd = MJ.mj_makeData(c->mjm)) == NULL)
        return snprintf(why, why_size, "MuJoCo made no data for the model"), -1;
    c->qx = calloc((size_t)(c->nq + c->nv), sizeof(double));
    c->applied = calloc((size_t)(c->nv + 6 * c->nbody), sizeof(double));
    if (c->qx == NULL || c->applied == NULL)
        return snprintf(why, why_size, "out of memory"), -1;
    MJ.mj_getState(c->mjm, c->mjd, c->qx, p->mj_qpos | p->mj_qvel);
    for (int b = 0; b <= n; b++) {
        double *q = c->qx + c->qadr[b];
        for (int j = 0; j < 3; j++)
            q[j] = p->x0[3 * b + j];
        if (c->free[b])
            q[3] = 1.0;
    }
    MJ.mj_setState(c->mjm, c->mjd, c->qx, p->mj_qpos | p->mj_qvel);
    return 0;
}

PLANTCORE_EXPORT plantcore *plantcore_new(const plantcore_params *p, char *why, int why_size)
{
    const int mujoco = p->engine == PLANTCORE_MUJOCO;
    if (p->engine != PLANTCORE_BULLET && !mujoco) {
        snprintf(why, why_size, "parameters out of range");
        return NULL;
    }
    if (!(mujoco ? mj_bound : bound)) {
        snprintf(why, why_size, mujoco ? "the MuJoCo functions are not bound" : "the Bullet functions are not bound");
        return NULL;
    }
    const int n = p->n, quad = p->vehicle == PLANTCORE_QUADROTOR;
    if (n < 1 || p->law < PLANTCORE_LINEAR || p->law > PLANTCORE_TETHER || p->vehicle < PLANTCORE_POINT ||
        p->vehicle > PLANTCORE_QUADROTOR) {
        snprintf(why, why_size, "parameters out of range");
        return NULL;
    }
    plantcore *c = calloc(1, sizeof *c);
    if (c == NULL) {
        snprintf(why, why_size, "out of memory");
        return NULL;
    }
    const int n_sensors = 9 * n + 3 + (quad ? 3 * n : 0);
    const int doubles = (n + 1) + 9 * n + STATE * (n + 1) + 9 * (n + 1) + 3 * n * 6 + n_sensors + 3 * n + 4 * n +
                        3 * n + 6 * (n + 1);
    double *pool = calloc((size_t)doubles, sizeof(double)), *next = pool;
    c->bodies = calloc((size_t)n + 1, sizeof(int));
    if (pool == NULL || c->bodies == NULL) {
        snprintf(why, why_size, "out of memory");
        free(pool), free(c->bodies), free(c);
        return NULL;
    }
    c->p = *p;
    c->mass = take(&next, n + 1), c->r = take(&next, 3 * n), c->C = take(&next, 3 * n), c->b2c = take(&next, 3 * n);
    c->state = take(&next, STATE * (n + 1)), c->R = take(&next, 9 * (n + 1));
    c->W = take(&next, 3 * n), c->qa = take(&next, 3 * n), c->pa = take(&next, 3 * n);
    c->z = take(&next, 3 * n), c->zdot = take(&next, 3 * n), c->f = take(&next, 3 * n);
    c->sensors = take(&next, n_sensors), c->F = take(&next, 3 * n), c->omega = take(&next, 4 * n);
    c->thrust = take(&next, n), c->sat = take(&next, n), c->sat_count = take(&next, n);
    c->out = take(&next, 6 * (n + 1));
    c->n_sensors = n_sensors;
    memcpy(c->mass, p->mass, sizeof(double) * n);
    c->mass[n] = p->payload_mass;
    memcpy(c->r, p->r, sizeof(double) * 3 * n);
    memcpy(c->C, p->C, sizeof(double) * 3 * n);
    if (quad) {
        memcpy(c->b2c, p->b2c, sizeof(double) * 3 * n);
        memcpy(c->omega, p->omega0, sizeof(double) * 4 * n);
        memcpy(c->thrust, p->thrust0, sizeof(double) * n);
    }
    c->ground[0] = INFINITY;

    if (mujoco) {
        if (start_mujoco(c, why, why_size)) {
            plantcore_free(c);
            return NULL;
        }
        read_state(c);
        observe(c);
        return c;
    }
    /* what pybullet.connect(DIRECT) and plant/reference.py's set-up send */
    c->client = B3.b3ConnectPhysicsDirect();
    if (c->client == NULL || !B3.b3CanSubmitCommand(c->client)) {
        snprintf(why, why_size, "b3ConnectPhysicsDirect gave no client");
        plantcore_free(c);
        return NULL;
    }
    if (B3.b3GetStatusType(submit(c, B3.b3InitSyncBodyInfoCommand(c->client))) != PLANTCORE_SYNC_BODY_INFO_COMPLETED ||
        B3.b3GetStatusType(submit(c, B3.b3InitSyncUserDataCommand(c->client))) != PLANTCORE_SYNC_USER_DATA_COMPLETED) {
        snprintf(why, why_size, "the new Bullet client did not synchronise");
        plantcore_free(c);
        return NULL;
    }
    b3SharedMemoryCommandHandle cmd = B3.b3InitResetSimulationCommand(c->client);
    B3.b3InitResetSimulationSetFlags(cmd, 0);
    submit(c, cmd);
    cmd = B3.b3InitPhysicsParamCommand(c->client);
    B3.b3PhysicsParamSetGravity(cmd, 0.0, 0.0, -p->gravity);
    submit(c, cmd);
    cmd = B3.b3InitPhysicsParamCommand(c->client);
    B3.b3PhysicsParamSetTimeStep(cmd, p->dt);
    submit(c, cmd);
    cmd = B3.b3InitPhysicsParamCommand(c->client);
    B3.b3PhysicsParamSetNumSubSteps(cmd, 0);
    B3.b3PhysicsParameterSetDeterministicOverlappingPairs(cmd, 1);
    submit(c, cmd);
    /* the payload first, then the agents (their ids: n, 0 .. n-1 in bodies) */
    c->bodies[n] = make_body(c, p->payload_mass, p->x0 + 3 * n, quad ? p->payload_inertia : NULL);
    for (int i = 0; i < n && c->bodies[n] >= 0; i++)
        if ((c->bodies[i] = make_body(c, p->mass[i], p->x0 + 3 * i, quad ? p->quad_inertia : NULL)) < 0)
            break;
    for (int b = 0; b <= n; b++)
        if (c->bodies[b] < 0) {
            snprintf(why, why_size, "Bullet did not create a body");
            plantcore_free(c);
            return NULL;
        }
    if (read_state(c)) {
        snprintf(why, why_size, "%s", c->error);
        plantcore_free(c);
        return NULL;
    }
    observe(c);
    return c;
}

PLANTCORE_EXPORT void plantcore_free(plantcore *c)
{
    if (c == NULL)
        return;
    if (c->client != NULL)
        B3.b3DisconnectSharedMemory(c->client);
    if (c->mjd != NULL)
        MJ.mj_deleteData(c->mjd);
    if (c->mjm != NULL)
        MJ.mj_deleteModel(c->mjm);
    free(c->free), free(c->qx), free(c->applied);
    free(c->mass); /* the pool */
    free(c->bodies);
    free(c);
}

PLANTCORE_EXPORT double *plantcore_buffer(plantcore *c, const char *name, int *count)
{
    const int n = c->p.n;
    struct { const char *name; double *at; int count; } parts[] = {
        {"state", c->state, STATE * (n + 1)}, {"R", c->R, 9 * (n + 1)}, {"W", c->W, 3 * n}, {"qa", c->qa, 3 * n},
        {"pa", c->pa, 3 * n}, {"z", c->z, 3 * n}, {"f", c->f, 3 * n}, {"sensors", c->sensors, c->n_sensors},
        {"F", c->F, 3 * n}, {"omega", c->omega, 4 * n}, {"thrust", c->thrust, n}, {"sat", c->sat, n},
        {"sat_count", c->sat_count, n}, {"ground", c->ground, 2}};
    for (size_t k = 0; k < sizeof parts / sizeof parts[0]; k++)
        if (strcmp(parts[k].name, name) == 0) {
            *count = parts[k].count;
            return parts[k].at;
        }
    *count = 0;
    return NULL;
}

PLANTCORE_EXPORT void plantcore_set_wind(plantcore *c, double wx, double wy, double wz)
{
    c->wind[0] = wx, c->wind[1] = wy, c->wind[2] = wz;
}

PLANTCORE_EXPORT int plantcore_set_mass(plantcore *c, int body, double mass)
{
    if (body >= 0 && body <= c->p.n && c->p.engine == PLANTCORE_MUJOCO && c->mjm != NULL) {
        c->mass[body] = mass; /* the model's own is the caller's (plantcore_set_model) */
        return 0;
    }
    if (body < 0 || body > c->p.n || c->client == NULL)
        return -1;
    b3SharedMemoryCommandHandle cmd = B3.b3InitChangeDynamicsInfo(c->client);
    B3.b3ChangeDynamicsInfoSetMass(cmd, c->bodies[body], -1, mass);
    submit(c, cmd);
    c->mass[body] = mass;
    return 0;
}

PLANTCORE_EXPORT int plantcore_dynamics(plantcore *c, int body, double out[6])
{
    struct b3DynamicsInfo info;
    if (body < 0 || body > c->p.n || c->client == NULL)
        return -1;
    b3SharedMemoryStatusHandle st = submit(c, B3.b3GetDynamicsInfoCommandInit(c->client, c->bodies[body], -1));
    if (B3.b3GetStatusType(st) != PLANTCORE_DYNAMICS_INFO_COMPLETED || !B3.b3GetDynamicsInfo(st, &info))
        return -1;
    out[0] = info.m_mass;
    for (int j = 0; j < 3; j++)
        out[1 + j] = info.m_localInertialDiagonal[j];
    out[4] = info.m_linearDamping;
    out[5] = info.m_angularDamping;
    return 0;
}

PLANTCORE_EXPORT int plantcore_set_model(plantcore *c, const void *mjb, int size)
{
    if (c->p.engine != PLANTCORE_MUJOCO || c->mjm == NULL || mjb == NULL || size <= 0)
        return fail(c, "not a MuJoCo plant"), -1;
    mjModel_ *m = MJ.mj_loadModelBuffer(mjb, size);
    if (m == NULL)
        return fail(c, "MuJoCo did not load the model's MJB bytes"), -1;
    if (MJ.mj_stateSize(m, c->p.mj_qpos) != c->nq || MJ.mj_stateSize(m, c->p.mj_qvel) != c->nv) {
        MJ.mj_deleteModel(m);
        return fail(c, "the MuJoCo model does not have the plant's bodies"), -1;
    }
    MJ.mj_deleteModel(c->mjm);
    c->mjm = m;
    return 0;
}

/* MuJoCo: mujoco_world.MuJoCoCore.reset_body's conversions (the quaternion (x, y, z, w) as (w, x, y, z), the world
 * angular velocity as the body one R^T w, R^T the rotation of the conjugate quaternion). */
static int reset_mujoco(plantcore *c, int body, const double *pos, const double *quat, const double *vel,
                        const double *ang)
{
    const int sig = c->p.mj_qpos | c->p.mj_qvel;
    MJ.mj_getState(c->mjm, c->mjd, c->qx, sig);
    double *q = c->qx + c->qadr[body], *v = c->qx + c->nq + c->vadr[body];
    for (int j = 0; j < 3; j++) {
        if (pos != NULL)
            q[j] = pos[j];
        if (vel != NULL)
            v[j] = vel[j];
    }
    if (c->free[body]) {
        if (quat != NULL)
            q[3] = quat[3], q[4] = quat[0], q[5] = quat[1], q[6] = quat[2];
        if (ang != NULL) {
            const double conj[4] = {q[3] * 1.0, q[4] * -1.0, q[5] * -1.0, q[6] * -1.0};
            rotate_wxyz(conj, ang, v + 3);
        }
    }
    MJ.mj_setState(c->mjm, c->mjd, c->qx, sig);
    read_state(c);
    observe(c);
    return 0;
}

PLANTCORE_EXPORT int plantcore_reset_body(plantcore *c, int body, const double *pos, const double *quat,
                                          const double *vel, const double *ang)
{
    if (body >= 0 && body <= c->p.n && c->p.engine == PLANTCORE_MUJOCO && c->mjd != NULL)
        return reset_mujoco(c, body, pos, quat, vel, ang);
    if (body < 0 || body > c->p.n || c->client == NULL)
        return -1;
    b3SharedMemoryCommandHandle cmd = B3.b3CreatePoseCommandInit(c->client, c->bodies[body]);
    if (pos != NULL)
        B3.b3CreatePoseCommandSetBasePosition(cmd, pos[0], pos[1], pos[2]);
    if (quat != NULL)
        B3.b3CreatePoseCommandSetBaseOrientation(cmd, quat[0], quat[1], quat[2], quat[3]);
    if (vel != NULL)
        B3.b3CreatePoseCommandSetBaseLinearVelocity(cmd, vel);
    if (ang != NULL)
        B3.b3CreatePoseCommandSetBaseAngularVelocity(cmd, ang);
    submit(c, cmd);
    if (read_state(c))
        return -1;
    observe(c);
    return 0;
}
