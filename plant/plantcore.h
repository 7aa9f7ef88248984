/* plantcore.h: the plant's one C core, on Bullet's public C client API.
 *
 * The core creates and owns a DIRECT Bullet client (b3ConnectPhysicsDirect), builds the bodies
 * (agents, then the payload; quadrotors with their inertia), sets gravity, the time step and the
 * engine parameters as plant/reference.py does through pybullet's Python API, and per physics
 * substep applies the forces and torques, steps and reads the states. It holds every contact law
 * (one `law` switch: linear, quartic, tether; paper eqs. 3, 4), the point agents' and the payload's
 * forces (eqs. 7, 8), the quadrotor's arithmetic (mixer, attitude loop, rotor model, applied
 * force: plant/flight.py is its readable form), and the ground (a one-sided penalty force).
 * plant/reference.py is the same in numpy, and the tests hold the two to the same bits.
 *
 * The engine is a field (plantcore_params.engine): Bullet, as above, or MuJoCo (below, "MuJoCo's C
 * API"): then the core steps a MuJoCo model instead of a Bullet client, and everything above the
 * engine (the laws, the forces, the quadrotor's arithmetic, the ground, the buffers) is the same
 * code; plant/mujoco_world.py's MuJoCoCore is that path's numpy form.
 *
 * Nothing here is Bullet's: the declarations below are written from Bullet's public headers
 * PhysicsClientC_API.h, PhysicsDirectC_API.h and SharedMemoryPublic.h (API version 202010061,
 * pybullet 3.2.7). The functions are looked up by name in the already loaded pybullet module
 * (plant/core.py: the names come from plantcore_b3_names, in this header's order), so nothing is
 * linked against Bullet and only exported functions are used.
 *
 * No struct is mirrored by hand on the Python side: plantcore_params_fields lists every field of
 * plantcore_params with its kind, count and offset; plant/core.py builds its ctypes structure from
 * that table and checks the sizes. Build: C99, -O2 -ffp-contract=off -fno-fast-math (no fused
 * multiply-adds, no reordering: every operation is the IEEE double operation numpy does).
 */
#ifndef COOPCL_PLANTCORE_H
#define COOPCL_PLANTCORE_H

#include <stddef.h>

#define PLANTCORE_EXPORT __attribute__((visibility("default")))
#define PLANTCORE_ABI 2
#define PLANTCORE_API_VERSION 202010061 /* SHARED_MEMORY_MAGIC_NUMBER of the headers read */

/* ------------------------------------------------------------------ Bullet's C client API */
typedef struct plantcore_b3_client_ *b3PhysicsClientHandle;
typedef struct plantcore_b3_command_ *b3SharedMemoryCommandHandle;
typedef struct plantcore_b3_status_ *b3SharedMemoryStatusHandle;

/* SharedMemoryPublic.h: struct b3DynamicsInfo */
struct b3DynamicsInfo {
    double m_mass;
    double m_localInertialDiagonal[3];
    double m_localInertialFrame[7];
    double m_lateralFrictionCoeff;
    double m_rollingFrictionCoeff;
    double m_spinningFrictionCoeff;
    double m_restitution;
    double m_contactStiffness;
    double m_contactDamping;
    int m_activationState;
    int m_bodyType;
    double m_angularDamping;
    double m_linearDamping;
    double m_ccdSweptSphereRadius;
    double m_contactProcessingThreshold;
    int m_frictionAnchor;
    double m_collisionMargin;
    int m_dynamicType;
};

/* SharedMemoryPublic.h: EnumSharedMemoryServerStatus values, EF_WORLD_FRAME */
enum {
    PLANTCORE_ACTUAL_STATE_COMPLETED = 21,      /* CMD_ACTUAL_STATE_UPDATE_COMPLETED */
    PLANTCORE_STEP_COMPLETED = 26,              /* CMD_STEP_FORWARD_SIMULATION_COMPLETED */
    PLANTCORE_SYNC_BODY_INFO_COMPLETED = 66,    /* CMD_SYNC_BODY_INFO_COMPLETED */
    PLANTCORE_DYNAMICS_INFO_COMPLETED = 77,     /* CMD_GET_DYNAMICS_INFO_COMPLETED */
    PLANTCORE_MULTI_BODY_COMPLETED = 84,        /* CMD_CREATE_MULTI_BODY_COMPLETED */
    PLANTCORE_SYNC_USER_DATA_COMPLETED = 100,   /* CMD_SYNC_USER_DATA_COMPLETED */
    PLANTCORE_WORLD_FRAME = 2                   /* EF_WORLD_FRAME */
};

/* X(return type, name, parameter list): every Bullet function the core calls. */
#define PLANTCORE_B3_FUNCTIONS(X) \
    X(b3PhysicsClientHandle, b3ConnectPhysicsDirect, (void)) \
    X(void, b3DisconnectSharedMemory, (b3PhysicsClientHandle)) \
    X(int, b3CanSubmitCommand, (b3PhysicsClientHandle)) \
    X(b3SharedMemoryStatusHandle, b3SubmitClientCommandAndWaitStatus, (b3PhysicsClientHandle, b3SharedMemoryCommandHandle)) \
    X(int, b3GetStatusType, (b3SharedMemoryStatusHandle)) \
    X(b3SharedMemoryCommandHandle, b3InitSyncBodyInfoCommand, (b3PhysicsClientHandle)) \
    X(b3SharedMemoryCommandHandle, b3InitSyncUserDataCommand, (b3PhysicsClientHandle)) \
    X(b3SharedMemoryCommandHandle, b3InitResetSimulationCommand, (b3PhysicsClientHandle)) \
    X(int, b3InitResetSimulationSetFlags, (b3SharedMemoryCommandHandle, int)) \
    X(b3SharedMemoryCommandHandle, b3InitPhysicsParamCommand, (b3PhysicsClientHandle)) \
    X(int, b3PhysicsParamSetGravity, (b3SharedMemoryCommandHandle, double, double, double)) \
    X(int, b3PhysicsParamSetTimeStep, (b3SharedMemoryCommandHandle, double)) \
    X(int, b3PhysicsParamSetNumSubSteps, (b3SharedMemoryCommandHandle, int)) \
    X(int, b3PhysicsParameterSetDeterministicOverlappingPairs, (b3SharedMemoryCommandHandle, int)) \
    X(b3SharedMemoryCommandHandle, b3CreateMultiBodyCommandInit, (b3PhysicsClientHandle)) \
    X(int, b3CreateMultiBodyBase, (b3SharedMemoryCommandHandle, double, int, int, const double *, const double *, \
                                   const double *, const double *)) \
    X(int, b3GetStatusBodyIndex, (b3SharedMemoryStatusHandle)) \
    X(b3SharedMemoryCommandHandle, b3InitChangeDynamicsInfo, (b3PhysicsClientHandle)) \
    X(int, b3ChangeDynamicsInfoSetMass, (b3SharedMemoryCommandHandle, int, int, double)) \
    X(int, b3ChangeDynamicsInfoSetLocalInertiaDiagonal, (b3SharedMemoryCommandHandle, int, int, const double *)) \
    X(int, b3ChangeDynamicsInfoSetLinearDamping, (b3SharedMemoryCommandHandle, int, double)) \
    X(int, b3ChangeDynamicsInfoSetAngularDamping, (b3SharedMemoryCommandHandle, int, double)) \
    X(int, b3ChangeDynamicsInfoSetMaxJointVelocity, (b3SharedMemoryCommandHandle, int, double)) \
    X(b3SharedMemoryCommandHandle, b3GetDynamicsInfoCommandInit, (b3PhysicsClientHandle, int, int)) \
    X(int, b3GetDynamicsInfo, (b3SharedMemoryStatusHandle, struct b3DynamicsInfo *)) \
    X(b3SharedMemoryCommandHandle, b3CreatePoseCommandInit, (b3PhysicsClientHandle, int)) \
    X(int, b3CreatePoseCommandSetBasePosition, (b3SharedMemoryCommandHandle, double, double, double)) \
    X(int, b3CreatePoseCommandSetBaseOrientation, (b3SharedMemoryCommandHandle, double, double, double, double)) \
    X(int, b3CreatePoseCommandSetBaseLinearVelocity, (b3SharedMemoryCommandHandle, const double *)) \
    X(int, b3CreatePoseCommandSetBaseAngularVelocity, (b3SharedMemoryCommandHandle, const double *)) \
    X(b3SharedMemoryCommandHandle, b3RequestActualStateCommandInit, (b3PhysicsClientHandle, int)) \
    X(int, b3GetStatusActualState, (b3SharedMemoryStatusHandle, int *, int *, int *, const double **, \
                                    const double **, const double **, const double **)) \
    X(b3SharedMemoryCommandHandle, b3ApplyExternalForceCommandInit, (b3PhysicsClientHandle)) \
    X(void, b3ApplyExternalForce, (b3SharedMemoryCommandHandle, int, int, const double *, const double *, int)) \
    X(void, b3ApplyExternalTorque, (b3SharedMemoryCommandHandle, int, int, const double *, int)) \
    X(b3SharedMemoryCommandHandle, b3InitStepSimulationCommand, (b3PhysicsClientHandle))

#define PLANTCORE_B3_POINTER(ret, name, args) ret (*name) args;
typedef struct {
    PLANTCORE_B3_FUNCTIONS(PLANTCORE_B3_POINTER)
} plantcore_b3;

/* The names of plantcore_b3's functions in its order, NULL-terminated, and the call that takes their
 * addresses (the same order). 0, or 1 + the index of a missing one. */
PLANTCORE_EXPORT extern const char *const plantcore_b3_names[];
PLANTCORE_EXPORT int plantcore_bind(void *const *addresses);
PLANTCORE_EXPORT const plantcore_b3 *plantcore_api(void);

/* ------------------------------------------------------------------ MuJoCo's C API (the second engine)
 * The functions of mujoco.h the core calls, declared from that public header (MuJoCo 3.x, 4.x) with the
 * model and data opaque: the core never reads a field of mjModel or mjData, so nothing depends on their
 * layout. The state goes in and out through mj_getState and mj_setState, whose component bits
 * (mjtState: they moved between MuJoCo versions) the caller passes in plantcore_params. The model is the
 * caller's, loaded here from its MJB bytes (mj_saveModel in Python, mj_loadModelBuffer here). The
 * functions are looked up by name in the mujoco package's own libmujoco (plant/core.py), and bound only
 * when a MuJoCo plant starts; a core without them runs Bullet plants as before. */
typedef struct plantcore_mj_model_ mjModel_;
typedef struct plantcore_mj_data_ mjData_;

#define PLANTCORE_MJ_FUNCTIONS(X) \
    X(int, mj_version, (void)) \
    X(mjModel_ *, mj_loadModelBuffer, (const void *, long long)) \
    X(void, mj_deleteModel, (mjModel_ *)) \
    X(mjData_ *, mj_makeData, (const mjModel_ *)) \
    X(void, mj_deleteData, (mjData_ *)) \
    X(int, mj_stateSize, (const mjModel_ *, int)) \
    X(void, mj_getState, (const mjModel_ *, const mjData_ *, double *, int)) \
    X(void, mj_setState, (const mjModel_ *, mjData_ *, const double *, int)) \
    X(void, mj_step, (const mjModel_ *, mjData_ *))

typedef struct {
    PLANTCORE_MJ_FUNCTIONS(PLANTCORE_B3_POINTER)
} plantcore_mj;

/* As plantcore_b3_names and plantcore_bind, for MuJoCo's functions. */
PLANTCORE_EXPORT extern const char *const plantcore_mj_names[];
PLANTCORE_EXPORT int plantcore_bind_mujoco(void *const *addresses);

/* ------------------------------------------------------------------ the plant */
/* Laws and vehicles by name (NULL-terminated; the index is the code). */
PLANTCORE_EXPORT extern const char *const plantcore_law_names[];     /* "linear", "quartic", "tether" */
PLANTCORE_EXPORT extern const char *const plantcore_vehicle_names[]; /* "point", "quadrotor" */
enum { PLANTCORE_LINEAR, PLANTCORE_QUARTIC, PLANTCORE_TETHER };
enum { PLANTCORE_POINT, PLANTCORE_QUADROTOR };
PLANTCORE_EXPORT extern const char *const plantcore_engine_names[]; /* "pybullet", "mujoco" */
enum { PLANTCORE_BULLET, PLANTCORE_MUJOCO };

/* What the core needs, all SI, world frame unless "body". Arrays: agents in order. */
typedef struct {
    int n;               /* agents */
    int vehicle;         /* PLANTCORE_POINT | PLANTCORE_QUADROTOR */
    int law;             /* PLANTCORE_LINEAR | _QUARTIC | _TETHER */
    int planar;          /* point agents in dimension = 2: every z force and velocity z multiplied by 0.0 */
    int free_payload;    /* quadrotor: payload.rotation = "free" (it turns; forces at the attachment points) */
    int has_lag;         /* quadrotor: motor_time_constant > 0 */
    int ground;          /* the floor at ground_height */
    double gravity;      /* g, m/s^2, along -z (0 in the plane) */
    double dt;           /* physics step h / physics_substeps, s */
    double max_velocity; /* Bullet's velocity clamp, lifted (m/s, rad/s) */
    double stiffness;    /* linear: k (N/m); quartic: b (N/m^3); tether: k (N/m) */
    double rest_length;  /* tether: L, m */
    double damping;      /* tether: c, N s/m */
    double F_d[3];       /* disturbance, N; the payload feels -F_d (eq. 7) */
    double ground_height;   /* m */
    double ground_omega;    /* the floor's penalty: k = m omega^2, c = 2 m omega (critically damped), 1/s */
    double payload_mass;    /* M_c, kg */
    double payload_inertia[3]; /* kg m^2, quadrotor plant only */
    double quad_inertia[3];    /* J, kg m^2 */
    double k_f;          /* rotor thrust coefficient, N s^2 */
    double lag;          /* exp(-dt / tau_m) */
    double A[16];        /* mixer, row-major: [T, M_x, M_y, M_z] = A [omega_j^2] */
    double A_inv[16];
    double neg_k_R[3];   /* -k_R */
    double k_W[3];
    double w_lo, w_hi;   /* omega_min^2, omega_max^2 */
    double d[3];         /* quadrotor.attach_offset, body frame, m */
    const double *mass;  /* [n] m_i, kg */
    const double *x0;    /* [3 (n + 1)] start positions, agents then the payload, m */
    const double *r;     /* [3 n] attachment points r_i, payload frame, m */
    const double *C;     /* [3 n] drag C_i, kg/m */
    const double *b2c;   /* [3 n] quadrotor: (-sin yaw_i, cos yaw_i, 0), the held heading */
    const double *omega0;  /* [4 n] quadrotor: rotor speeds at t = 0, rad/s */
    const double *thrust0; /* [n] quadrotor: their thrust, N */
    int engine;          /* PLANTCORE_BULLET (0, the default) | PLANTCORE_MUJOCO */
    /* MuJoCo: the model's MJB bytes (bodies agent1..agentN, payload after the world body: a free joint for a
     * quadrotor and a turning payload, else three slide joints along x, y, z), and mjtState's bits of
     * qpos, qvel, qfrc_applied, xfrc_applied in the loaded library's numbering */
    const void *mjb;
    int mjb_size;
    int mj_qpos, mj_qvel, mj_qfrc, mj_xfrc;
} plantcore_params;

/* The layout of plantcore_params: name, kind ('i' int, 'd' double, 'p' pointer), count, offset. */
typedef struct {
    const char *name;
    char kind;
    int count;
    size_t offset;
} plantcore_field;
PLANTCORE_EXPORT extern const plantcore_field plantcore_params_fields[]; /* ends with name NULL */
PLANTCORE_EXPORT size_t plantcore_params_size(void);
PLANTCORE_EXPORT int plantcore_abi(void);

typedef struct plantcore plantcore;

/* A new plant: its client, its bodies, its first reading; NULL with the reason in why. */
PLANTCORE_EXPORT plantcore *plantcore_new(const plantcore_params *p, char *why, int why_size);
PLANTCORE_EXPORT void plantcore_free(plantcore *c);

/* Its buffers by name (doubles, owned by the core; count set): "state" 13 (n + 1): px py pz qx qy qz qw
 * vx vy vz wx wy wz per body (w: world angular velocity); "R" 9 (n + 1) (row-major, body to world); "W" 3 n
 * (body frame); "qa", "pa" 3 n (the agents' and the payload's attachment points); "z", "f" 3 n (eqs. 3, 4);
 * "sensors" 9 n + 3 (+ 3 n for quadrotors: the applied force); "F" 3 n (the held commands, written by the
 * caller); "omega" 4 n, "thrust" n; "sat" n (the last substep's saturation flags), "sat_count" n (saturated
 * substeps of the last plantcore_advance); "ground" 2 (lowest body altitude since the start, m; body-substeps
 * in contact with the ground). NULL for another name. */
PLANTCORE_EXPORT double *plantcore_buffer(plantcore *c, const char *name, int *count);

/* ``substeps`` physics substeps with the held commands: the number of saturated mixers summed over them (0 for
 * point agents), or -1 (plantcore_error says why). */
PLANTCORE_EXPORT int plantcore_advance(plantcore *c, int substeps);
PLANTCORE_EXPORT const char *plantcore_error(const plantcore *c);
PLANTCORE_EXPORT void plantcore_set_wind(plantcore *c, double wx, double wy, double wz);
PLANTCORE_EXPORT int plantcore_set_mass(plantcore *c, int body, double mass);
/* body b's dynamics (mass, inertia diagonal 3, linear and angular damping): 0, or -1. */
PLANTCORE_EXPORT int plantcore_dynamics(plantcore *c, int body, double out[6]);
/* Teleport body b (agents 0..n-1, then the payload): position, quaternion (x, y, z, w), velocity and world
 * angular velocity, each skipped when NULL; then the state is read again. 0, or an error. */
PLANTCORE_EXPORT int plantcore_reset_body(plantcore *c, int body, const double *pos, const double *quat,
                                          const double *vel, const double *ang);
/* The contact law of p (its law, stiffness, rest_length, damping) on ``count`` deflections z and rates zd
 * (3 each, m and m/s) into f (N): what the plant computes at every substep, for the tests. */
PLANTCORE_EXPORT void plantcore_contact_forces(const plantcore_params *p, int count, const double *z,
                                               const double *zd, double *f);
/* MuJoCo: replace the model by the one of these MJB bytes (the same bodies; a changed mass and its derived
 * constants, which mj_setConst computed on the caller's model), keeping the data. 0, or -1. */
PLANTCORE_EXPORT int plantcore_set_model(plantcore *c, const void *mjb, int size);
/* For bench/floor.c: the client and the Bullet body ids (agents, then the payload). */
PLANTCORE_EXPORT b3PhysicsClientHandle plantcore_client(const plantcore *c);
PLANTCORE_EXPORT const int *plantcore_bodies(const plantcore *c);

#endif
