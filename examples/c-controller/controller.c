/*
 * amb-hil C controller: a device under test (docs/dut.md) for the magnetically levitated
 * milling spindle, written against the Linux SocketCAN API only (CAN_RAW, CAN FD frames).
 *
 *   gcc -O2 -Wall -Wextra -Werror -o controller controller.c -lm -ldl
 *   ./controller --iface vcan0 [--profile fd|classic] [--out DIR] [--clock lockstep|realtime]
 *                [--sensor-timeout-ms N]
 *   ./controller --bus local:NAME ...   (the bench's own buses, through libamb_bus.so: a second
 *                "CAN driver" behind the same two calls, for hosts without SocketCAN)
 *   ./controller --selftest        (E2E CRC and packing against docs/dut.md's worked examples)
 *
 * Frames are hand-coded from can-protocol/amb.dbc (start bit | size, factor), as firmware
 * does: nothing here is generated.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <dlfcn.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include <linux/can.h>
#include <linux/can/raw.h>

#ifndef CANFD_FDF
#define CANFD_FDF 0x04
#endif

/* ------------------------------------------------------------------------------------------
 * Nominal machine data, spindle/nominal.toml (the controller's model of the machine).
 * ------------------------------------------------------------------------------------------ */
#define ROTOR_MASS 10.0          /* [rotor] mass_kg */
#define ROTOR_J2 0.302           /* [rotor] transverse_inertia_kg_m2 */
#define X_BEARING_F 0.20         /* [layout] front_bearing_x_m */
#define X_BEARING_R (-0.20)      /* [layout] rear_bearing_x_m */
#define X_SENSOR_F 0.22          /* [layout] front_sensor_x_m */
#define X_SENSOR_R (-0.22)       /* [layout] rear_sensor_x_m */
#define AIR_GAP 0.5e-3           /* [radial_bearing] / [axial_bearing] air_gap_mm */
#define MU_MAG 3.6e-6            /* [*_bearing] mu_n_m2_per_a2: F = mu i^2 / g^2 */
#define R_COIL 1.0               /* [*_bearing] resistance_ohm */
#define F_BIAS 20.0              /* [*_bearing] bias_force_n */
#define I_LIMIT 5.0              /* [drive] current_limit_a */
#define U_DC_NOMINAL 48.0        /* [drive] dc_link_v (until DRV_STATUS tells) */
#define BACKUP_CLEARANCE 0.25e-3 /* [backup_bearing] radial_clearance_mm */
#define GRAVITY 9.81
#define SQRT3 1.7320508075688772

/* Magnet k of a radial bearing at alpha = 0, 120, 240 deg pulls along (cos a, -sin a). */
static const double NY[3] = {1.0, -0.5, -0.5};
static const double NZ[3] = {0.0, -0.8660254037844386, 0.8660254037844386};

/* ------------------------------------------------------------------------------------------
 * CAN ids (amb.dbc) and states (docs/dut.md §3, §5)
 * ------------------------------------------------------------------------------------------ */
enum {
    ID_HOST_MODE = 0x050,
    ID_CL_DUTY_A = 0x0A0,
    ID_CL_DUTY_B = 0x0A1,
    ID_FD_DUTY = 0x0B0,
    ID_CL_SENS_POS_A = 0x100,
    ID_CL_SENS_POS_B = 0x101,
    ID_CL_SENS_CUR_A = 0x102,
    ID_CL_SENS_CUR_B = 0x103,
    ID_FD_SENS = 0x120,
    ID_DRV_STATUS = 0x180,
    ID_HB_PLANT = 0x701,
    ID_HB_CTL = 0x702,
};
enum { ST_INIT, ST_IDLE, ST_LIFTOFF, ST_HOVER, ST_TRACKING, ST_LANDING, ST_FAULT };
enum {
    CA_NONE, CA_HOST, CA_LIFTOFF_DONE, CA_LANDING_DONE, CA_SENSOR_TIMEOUT, CA_E2E,
    CA_IMPLAUSIBLE, CA_LIMIT, CA_DRIVE, CA_STARTUP
};
enum { CMD_NOP, CMD_LEVITATE, CMD_LAND, CMD_TRACK_ON, CMD_TRACK_OFF, CMD_RESET, CMD_SHUTDOWN };

/* ------------------------------------------------------------------------------------------
 * E2E: CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xor-out 0xFF) over the data id 0x1000 + id
 * (low byte first) and payload bytes 1..n-1 (docs/dut.md §2).
 * ------------------------------------------------------------------------------------------ */
static uint8_t crc_table[256];

static void crc_init(void)
{
    for (int b = 0; b < 256; b++) {
        uint8_t s = (uint8_t)b;
        for (int k = 0; k < 8; k++)
            s = (s & 0x80) ? (uint8_t)((s << 1) ^ 0x1D) : (uint8_t)(s << 1);
        crc_table[b] = s;
    }
}

static uint8_t crc8_update(uint8_t s, const uint8_t *p, size_t n)
{
    while (n--)
        s = crc_table[s ^ *p++];
    return s;
}

static uint8_t e2e_crc(uint32_t id, const uint8_t *payload, size_t len)
{
    uint16_t did = (uint16_t)(0x1000 + id);
    uint8_t d[2] = {(uint8_t)(did & 0xFF), (uint8_t)(did >> 8)};
    uint8_t s = crc8_update(0xFF, d, 2);
    s = crc8_update(s, payload + 1, len - 1);
    return s ^ 0xFF;
}

/* ------------------------------------------------------------------------------------------
 * Intel (little-endian) signal packing at a DBC start bit.
 * ------------------------------------------------------------------------------------------ */
static uint64_t get_bits(const uint8_t *d, int start, int len)
{
    uint64_t v = 0;
    for (int i = 0; i < len; i++) {
        int b = start + i;
        v |= (uint64_t)((d[b >> 3] >> (b & 7)) & 1u) << i;
    }
    return v;
}

static int64_t get_signed(const uint8_t *d, int start, int len)
{
    uint64_t v = get_bits(d, start, len);
    if (v & (1ull << (len - 1)))
        return (int64_t)v - (int64_t)(1ull << len);
    return (int64_t)v;
}

static void put_bits(uint8_t *d, int start, int len, uint64_t v)
{
    for (int i = 0; i < len; i++) {
        int b = start + i;
        if ((v >> i) & 1u)
            d[b >> 3] |= (uint8_t)(1u << (b & 7));
        else
            d[b >> 3] &= (uint8_t)~(1u << (b & 7));
    }
}

/* raw = value / factor rounded half away from zero, limited to [lo, hi]. */
static void put_scaled(uint8_t *d, int start, int len, double value, double factor, long lo, long hi)
{
    long raw = isfinite(value) ? lround(value / factor) : 0;
    if (raw < lo)
        raw = lo;
    if (raw > hi)
        raw = hi;
    put_bits(d, start, len, (uint64_t)(int64_t)raw & ((1ull << len) - 1));
}

/* ------------------------------------------------------------------------------------------
 * The control law
 * ------------------------------------------------------------------------------------------ */
/* Coordinates of the rigid rotor: 0 y, 1 z (m), 2 theta, 3 psi (rad), 4 x (m). */
enum { CY, CZ, CTH, CPS, CX, NCO };

struct sensor_set {
    uint8_t counter;
    double pos[5];  /* probes: front y, front z, rear y, rear z, axial (m) */
    double cur[8];  /* coil currents (A) */
    int valid;      /* SensValid */
    unsigned bridges; /* BridgeEnable mask */
    unsigned drive_fault;
};

/* Probe supervision (docs/dut.md §3: "an implausible probe (at its range, a jump > 60 µm,
 * 40 identical readings, SensValid clear)"). */
#define SENSOR_RANGE 1.0e-3      /* [sensors] range_mm: +-1 mm */
#define STUCK_SAMPLES 40         /* identical readings in a row that make a probe stuck */
#define JUMP_LIMIT 60e-6         /* a reading that moves more than this in one period */

struct ctl {
    double T;               /* control period, s */
    /* gains */
    double k0[NCO], k1[NCO]; /* imposed error dynamics (s + lam)^2 per coordinate */
    double l1, l2, l3;      /* disturbance observer gains (triple pole at exp(-w_o T)) */
    double d_max[NCO];      /* largest disturbance acceleration the observer may claim */
    double tau;             /* sample to effect of a duty set (wire + compute), s */
    double kp_cur;          /* current loop proportional gain, V/A, at the nominal inductance */
    /* state machine */
    int state, cause;
    int fault_landing, fault_cause; /* a landing that ends in Fault */
    int shutdown;           /* exit once Idle or Fault */
    int hb_pending;         /* a transition not yet reported */
    /* observer: per coordinate position, velocity, disturbance acceleration at the last set */
    int have_est;
    double xh[NCO][3];
    double u_prev[NCO];     /* acceleration of the measured currents at the last set */
    double est[NCO], vel[NCO];
    /* probe supervision */
    int have_probe;         /* probe_prev valid */
    long probe_prev[5];     /* last reading of each probe, LSB 0.1 um */
    int same[5];            /* identical readings in a row */
    unsigned bad;           /* bit k: probe k flagged and replaced (until the next Levitate) */
    /* reference: raised-cosine ramp r0 -> r1 over ramp_T */
    double r0[NCO], r1[NCO], ramp_t, ramp_T;
    int ramp_init;          /* take r0 from the estimate at the next cycle */
    double wait_t;          /* LiftOff: time spent after the ramp waiting to settle */
    int e2e_run;            /* unusable periods in a row */
    /* current loop memory */
    double iref_prev[8];    /* last current references, A */
    double volt_prev[8];    /* last coil voltages commanded (after the bridge's limit), V */
    /* outputs, for the record */
    double ref[NCO], force[5], iref[8], duty[8];
    double udc;
    unsigned long periods;
};

static void ctl_init(struct ctl *c, double T)
{
    memset(c, 0, sizeof *c);
    c->T = T;
    int fd = T < 0.5e-3;
    /* Position loop (paper eq. 13-14): per coordinate a = a_ref + k1 (v_ref - v) + k0 (r - q) - d,
     * error dynamics (s + lam)^2 once the observer's d cancels the load. The inverse force law
     * at the estimated gaps cancels the magnets' negative stiffness, so each coordinate is a
     * double integrator. FD: 2 x 60 Hz radially and in tilt (a 60 N load on the tool sags the
     * centre by at most F / (m lam^2) = 42 um before the observer takes it over), 2 x 40 Hz
     * axially. Classic (1 kHz, ~0.83 ms of wire delay + 0.5 ms hold): 2 x 20 Hz. */
    double lam_r = 2.0 * M_PI * (fd ? 60.0 : 20.0);
    double lam_x = 2.0 * M_PI * (fd ? 40.0 : 15.0);
    for (int j = 0; j < NCO; j++) {
        double lam = j == CX ? lam_x : lam_r;
        c->k1[j] = 2.0 * lam;
        c->k0[j] = lam * lam;
    }
    /* Extended-state observer per coordinate on (q, v, d), q'' = u + d with u the acceleration
     * the *measured* coil currents make (force law, rigid body, gravity): d is what the model
     * does not know (a load on the tool, a contact, model error). Current-estimator form
     *   predict  x- = A x + B u,   correct  x = x- + L (meas - q-),
     * A = [1 T T^2/2; 0 1 T; 0 0 1], B = (T^2/2, T, 0); the error matrix (I - L C) A has the
     * triple pole p = exp(-w_o T) for l1 = 1 - p^3, l2 = 3 (1-p)^2 (1+p) / (2T),
     * l3 = (1-p)^3 / T^2. */
    double wo = 2.0 * M_PI * (fd ? 150.0 : 50.0);
    double p = exp(-wo * T);
    c->l1 = 1.0 - p * p * p;
    c->l2 = 1.5 * (1.0 - p) * (1.0 - p) * (1.0 + p) / T;
    c->l3 = (1.0 - p) * (1.0 - p) * (1.0 - p) / (T * T);
    /* What the bearings can do about a load: ~30 m/s^2 (300 N) on the centre, the same at
     * 0.2 m lever in tilt. A larger claim is a wound-up observer (a contact, a stuck probe). */
    for (int j = 0; j < NCO; j++)
        c->d_max[j] = (j == CTH || j == CPS) ? 150.0 : 30.0;
    /* Worst-case sample-to-effect delay (docs/dut.md §3): 205.6 us fd, 830 us classic. */
    c->tau = fd ? 205.6e-6 : 830e-6;
    /* Current loop: (R + kp) T / L = 0.3 at the nominal L = 2 mu / s = 14.4 mH. */
    double L = 2.0 * MU_MAG / AIR_GAP;
    c->kp_cur = 0.3 * L / T - R_COIL;
    c->state = ST_IDLE;
    c->cause = CA_STARTUP;
    c->udc = U_DC_NOMINAL;
}

static int levitating(int s)
{
    return s == ST_LIFTOFF || s == ST_HOVER || s == ST_TRACKING || s == ST_LANDING;
}

static void ctl_set_state(struct ctl *c, int state, int cause)
{
    if (state == c->state && cause == c->cause)
        return;
    c->state = state;
    c->cause = cause;
    c->hb_pending = 1;
}

static void start_landing(struct ctl *c, int fault_cause)
{
    c->fault_landing = fault_cause != 0;
    c->fault_cause = fault_cause;
    memcpy(c->r0, c->ref, sizeof c->r0);
    memset(c->r1, 0, sizeof c->r1);
    c->r1[CY] = -BACKUP_CLEARANCE - 5e-6;
    c->r1[CX] = c->ref[CX];
    c->ramp_t = 0.0;
    c->ramp_T = 0.3;
    c->ramp_init = 0;
    ctl_set_state(c, ST_LANDING, fault_cause ? fault_cause : CA_HOST);
}

static void go_fault(struct ctl *c, int cause)
{
    c->fault_landing = 0;
    ctl_set_state(c, ST_FAULT, cause);
}

/* A fault that lands first (docs/dut.md §3 "landing, then Fault"). */
static void fault_land(struct ctl *c, int cause)
{
    if (c->state == ST_LANDING && c->fault_landing)
        return;
    if (levitating(c->state))
        start_landing(c, cause);
    else if (c->state != ST_FAULT)
        go_fault(c, cause);
}

/* HOST_MODE Command (docs/dut.md §4). */
static void ctl_command(struct ctl *c, int cmd)
{
    switch (cmd) {
    case CMD_LEVITATE:
        if (c->state == ST_IDLE) {
            ctl_set_state(c, ST_LIFTOFF, CA_HOST);
            c->ramp_init = 1;
            c->ramp_t = 0.0;
            c->ramp_T = 0.3;
            c->wait_t = 0.0;
            /* A fresh start: the observer from the next set, every probe trusted again and
             * checked afresh (what was flagged while resting is not held against it). */
            c->have_est = 0;
            c->have_probe = 0;
            c->bad = 0;
            memset(c->same, 0, sizeof c->same);
        }
        break;
    case CMD_LAND:
        if (c->state == ST_LIFTOFF || c->state == ST_HOVER || c->state == ST_TRACKING)
            start_landing(c, 0);
        break;
    case CMD_RESET:
        if (c->state == ST_FAULT)
            ctl_set_state(c, ST_IDLE, CA_HOST);
        break;
    case CMD_SHUTDOWN:
        c->shutdown = 1;
        if (c->state == ST_LIFTOFF || c->state == ST_HOVER || c->state == ST_TRACKING)
            start_landing(c, 0);
        break;
    default: /* Nop; TrackOn/TrackOff: not implemented, the rotor stays in Hover */
        break;
    }
}

/* Unusable periods (lost sets) since the last usable one. */
static void ctl_lost(struct ctl *c, int n)
{
    c->e2e_run += n;
    c->periods += (unsigned long)n;
}

static double raised_cosine(double s, double *ds, double *dds)
{
    if (s >= 1.0) {
        *ds = *dds = 0.0;
        return 1.0;
    }
    *ds = 0.5 * M_PI * sin(M_PI * s);
    *dds = 0.5 * M_PI * M_PI * cos(M_PI * s);
    return 0.5 * (1.0 - cos(M_PI * s));
}

/* Air gaps of the eight magnets at a pose (gap of magnet k: nominal gap minus the bearing
 * plane's displacement along its pull direction), floored at 0.1 mm against a wild estimate. */
static void magnet_gaps(const double q[NCO], double g[8])
{
    const double xb[2] = {X_BEARING_F, X_BEARING_R};
    for (int b = 0; b < 2; b++) {
        double yb = q[CY] + xb[b] * q[CTH];
        double zb = q[CZ] - xb[b] * q[CPS];
        for (int k = 0; k < 3; k++)
            g[3 * b + k] = AIR_GAP - (NY[k] * yb + NZ[k] * zb);
    }
    g[6] = AIR_GAP - q[CX];
    g[7] = AIR_GAP + q[CX];
    for (int k = 0; k < 8; k++)
        g[k] = fmin(fmax(g[k], 0.1e-3), 1.0e-3);
}

/* The accelerations of the coordinates that coil currents i make at pose q: the force law
 * F = mu i^2 / g^2 per magnet, summed per bearing along (cos a, -sin a), through the rigid
 * body (the inverse of the allocation in ctl_cycle), gravity included. */
static void current_accel(const double q[NCO], const double i[8], double u[NCO])
{
    double g[8], f[8];
    magnet_gaps(q, g);
    for (int k = 0; k < 8; k++)
        f[k] = MU_MAG * i[k] * i[k] / (g[k] * g[k]);
    double Fy[2] = {0, 0}, Fz[2] = {0, 0};
    for (int b = 0; b < 2; b++) {
        for (int k = 0; k < 3; k++) {
            Fy[b] += NY[k] * f[3 * b + k];
            Fz[b] += NZ[k] * f[3 * b + k];
        }
    }
    u[CY] = (Fy[0] + Fy[1]) / ROTOR_MASS - GRAVITY;
    u[CZ] = (Fz[0] + Fz[1]) / ROTOR_MASS;
    u[CTH] = (X_BEARING_F * Fy[0] + X_BEARING_R * Fy[1]) / ROTOR_J2;
    u[CPS] = -(X_BEARING_F * Fz[0] + X_BEARING_R * Fz[1]) / ROTOR_J2;
    u[CX] = (f[6] - f[7]) / ROTOR_MASS;
}

/* Pose from the five probe readings: rigid rotor, probes at +-0.22 m (docs/dut.md §1). */
static void probes_to_pose(const double p[5], double e[NCO])
{
    double th = (p[0] - p[2]) / (X_SENSOR_F - X_SENSOR_R);
    double ps = (p[3] - p[1]) / (X_SENSOR_F - X_SENSOR_R);
    e[CY] = p[0] - X_SENSOR_F * th;
    e[CZ] = p[1] + X_SENSOR_F * ps;
    e[CTH] = th;
    e[CPS] = ps;
    e[CX] = p[4];
}

/* The readings the probes would give at pose q (runout aside). */
static void pose_to_probes(const double q[NCO], double p[5])
{
    p[0] = q[CY] + X_SENSOR_F * q[CTH];
    p[1] = q[CZ] - X_SENSOR_F * q[CPS];
    p[2] = q[CY] + X_SENSOR_R * q[CTH];
    p[3] = q[CZ] - X_SENSOR_R * q[CPS];
    p[4] = q[CX];
}

/* One observer prediction over a period with the mean known acceleration u. */
static void obs_predict(double x[3], double u, double T)
{
    double a = u + x[2];
    x[0] += T * x[1] + 0.5 * T * T * a;
    x[1] += T * a;
}

/* Probe supervision on one set (in LiftOff, Hover, Tracking): flags (bit k) the probes found
 * implausible now. A stuck probe repeats its reading exactly, where a live one shows the
 * probe noise (0.2 um rms at 0.1 um resolution): flagged on the 40th identical reading. */
static unsigned check_probes(struct ctl *c, const struct sensor_set *s, int contiguous)
{
    unsigned flag = 0;
    int hovering = c->state == ST_HOVER || c->state == ST_TRACKING;
    for (int k = 0; k < 5; k++) {
        long raw = lround(s->pos[k] * 1e7);
        if (c->have_probe && raw == c->probe_prev[k])
            c->same[k]++;
        else
            c->same[k] = 1;
        if (c->same[k] >= STUCK_SAMPLES)
            flag |= 1u << k;
        if (fabs(s->pos[k]) >= 0.999 * SENSOR_RANGE)
            flag |= 1u << k;
        /* A jump: the rotor cannot move 60 um in one period (0.24 m/s at 4 kHz). Only
         * hovering (a lift-off starts from the backup bearing on a moving reference), and
         * only between sets of consecutive periods. */
        if (hovering && c->have_probe && contiguous &&
            labs(raw - c->probe_prev[k]) > lround(JUMP_LIMIT * 1e7))
            flag |= 1u << k;
        c->probe_prev[k] = raw;
    }
    c->have_probe = 1;
    return flag;
}

/* One control cycle on a complete, new, valid sensor set: duties out (always 8 values). */
static void ctl_cycle(struct ctl *c, const struct sensor_set *s)
{
    const double T = c->T;
    c->periods++;
    int lost = c->e2e_run; /* periods without a usable set just before this one */

    /* Supervision (docs/dut.md §3, the subset this controller does). */
    if (levitating(c->state) && c->e2e_run > 8)
        go_fault(c, CA_E2E);
    c->e2e_run = 0;
    /* Drive faults while levitating only: a controller (re)started in Idle next to a drive
     * whose watchdog tripped stays Idle until the host's ResetFault re-arms the drive. */
    unsigned df = s->drive_fault;
    if (df != 0 && levitating(c->state)) {
        if (df == 1 && s->bridges != 0xFF)
            go_fault(c, CA_DRIVE);       /* watchdog: the bridges are off, at once */
        else
            fault_land(c, CA_DRIVE);
    }
    /* Implausible probes: controlled landing on the others, then Fault (6). */
    if (c->state == ST_LIFTOFF || c->state == ST_HOVER || c->state == ST_TRACKING) {
        unsigned flag = check_probes(c, s, lost == 0);
        if (flag) {
            c->bad |= flag;
            fault_land(c, CA_IMPLAUSIBLE);
        }
        if (!s->valid)
            fault_land(c, CA_IMPLAUSIBLE);
    } else {
        c->have_probe = 0; /* no history across a landing or a rest */
    }

    /* Observer prediction to this set: through the lost periods with the last known
     * acceleration, then over the last period with the mean of the accelerations the
     * measured currents make at its two ends (currents are sampled with the probes; the end
     * alone would lead the motion by half a period). */
    double u[NCO], e[NCO];
    probes_to_pose(s->pos, e);
    current_accel(c->have_est ? c->est : e, s->cur, u); /* gaps at the last estimate */
    double pred[NCO] = {0};
    if (c->have_est) {
        for (int j = 0; j < NCO; j++) {
            for (int n = 0; n < lost; n++)
                obs_predict(c->xh[j], c->u_prev[j], T);
            obs_predict(c->xh[j], lost ? u[j] : 0.5 * (u[j] + c->u_prev[j]), T);
            pred[j] = c->xh[j][0];
        }
    }

    /* Readings: a flagged probe is replaced by its mirror in the other plane (the same axis:
     * the rotor taken level in that axis, as the landing ramps it), or, with both planes
     * flagged (and for the axial probe), by the observer's prediction. The tilt of that axis
     * is then unobserved, and the magnets' negative stiffness (sqrt(k_s l^2 / J2) ~ 290 /s in
     * tilt) lays that end on its backup bearing within some 25 ms whatever the controller
     * does; the replacement keeps the rest of the landing sane. Without it a dead probe
     * (-1 mm) drives the other bearing to the current limit (4.76 A against 3.35 A on
     * fault_sensor_dead). */
    double p[5];
    memcpy(p, s->pos, sizeof p);
    if (c->bad && c->have_est) {
        double pp[5];
        pose_to_probes(pred, pp);
        for (int k = 0; k < 5; k++) {
            if (!(c->bad & (1u << k)))
                continue;
            int m = k < 4 ? k ^ 2 : k;
            p[k] = (m != k && !(c->bad & (1u << m))) ? s->pos[m] : pp[k];
        }
    }
    probes_to_pose(p, e);

    /* Observer correction. The disturbance stands still while landing (it would wind up
     * against the backup bearing, as an integrator does) and is limited to what the bearings
     * can carry. */
    if (!c->have_est) {
        for (int j = 0; j < NCO; j++) {
            c->xh[j][0] = e[j];
            c->xh[j][1] = 0.0;
            c->xh[j][2] = 0.0;
        }
        c->have_est = 1;
    } else {
        int freeze = c->state == ST_LANDING;
        for (int j = 0; j < NCO; j++) {
            double nu = e[j] - c->xh[j][0];
            c->xh[j][0] += c->l1 * nu;
            c->xh[j][1] += c->l2 * nu;
            if (!freeze)
                c->xh[j][2] = fmin(fmax(c->xh[j][2] + c->l3 * nu, -c->d_max[j]), c->d_max[j]);
        }
    }
    for (int j = 0; j < NCO; j++) {
        c->est[j] = c->xh[j][0];
        c->vel[j] = c->xh[j][1];
        c->u_prev[j] = u[j];
    }

    /* Reference. */
    double rd[NCO] = {0}, rdd[NCO] = {0};
    if (c->state == ST_LIFTOFF || c->state == ST_LANDING) {
        if (c->ramp_init) {
            memcpy(c->r0, c->est, sizeof c->r0);
            memset(c->r1, 0, sizeof c->r1);
            c->ramp_init = 0;
        }
        c->ramp_t += T;
        double ds, dds, sc = raised_cosine(c->ramp_t / c->ramp_T, &ds, &dds);
        for (int j = 0; j < NCO; j++) {
            double d = c->r1[j] - c->r0[j];
            c->ref[j] = c->r0[j] + d * sc;
            rd[j] = d * ds / c->ramp_T;
            rdd[j] = d * dds / (c->ramp_T * c->ramp_T);
        }
        if (c->ramp_t >= c->ramp_T) {
            if (c->state == ST_LANDING) {
                if (c->fault_landing)
                    go_fault(c, c->fault_cause);
                else
                    ctl_set_state(c, ST_IDLE, CA_LANDING_DONE);
            } else {
                int ok = fabs(c->est[CY]) < 10e-6 && fabs(c->est[CZ]) < 10e-6;
                if (ok)
                    ctl_set_state(c, ST_HOVER, CA_LIFTOFF_DONE);
                else if ((c->wait_t += T) > 0.5)
                    start_landing(c, CA_LIMIT);
            }
        }
    } else if (c->state == ST_HOVER || c->state == ST_TRACKING) {
        memset(c->ref, 0, sizeof c->ref);
        double ey = c->est[CY] - c->ref[CY], ez = c->est[CZ] - c->ref[CZ];
        double ef = fabs(s->pos[0]) > fabs(s->pos[1]) ? fabs(s->pos[0]) : fabs(s->pos[1]);
        double er = fabs(s->pos[2]) > fabs(s->pos[3]) ? fabs(s->pos[2]) : fabs(s->pos[3]);
        if (fabs(ey) > 150e-6 || fabs(ez) > 150e-6 || ef > 150e-6 || er > 150e-6)
            fault_land(c, CA_LIMIT);
    }

    if (!levitating(c->state)) {
        memset(c->force, 0, sizeof c->force);
        memset(c->iref, 0, sizeof c->iref);
        memset(c->iref_prev, 0, sizeof c->iref_prev);
        memset(c->volt_prev, 0, sizeof c->volt_prev);
        memset(c->duty, 0, sizeof c->duty);
        memcpy(c->ref, c->est, sizeof c->ref);
        return;
    }

    /* Position loop: demanded accelerations of each coordinate (paper eq. 13-14), the
     * observer's disturbance taken off: a load is carried by the bearings as soon as the
     * observer sees it, and what is left for the PD is its transient. */
    double a[NCO];
    for (int j = 0; j < NCO; j++) {
        double err = c->ref[j] - c->est[j];
        a[j] = rdd[j] + c->k1[j] * (rd[j] - c->vel[j]) + c->k0[j] * err - c->xh[j][2];
    }

    /* Forces of the bearings from the rigid-body model (paper eq. 6, 15):
     *   m (a_y + g) = Fyf + Fyr,  J2 a_theta = xf Fyf + xr Fyr,
     *   m a_z = Fzf + Fzr,        -J2 a_psi = xf Fzf + xr Fzr,   m a_x = Fx. */
    const double dx = X_BEARING_F - X_BEARING_R;
    double Ay = ROTOR_MASS * (a[CY] + GRAVITY), By = ROTOR_J2 * a[CTH];
    double Az = ROTOR_MASS * a[CZ], Bz = -ROTOR_J2 * a[CPS];
    double Fy[2] = {(By - X_BEARING_R * Ay) / dx, (X_BEARING_F * Ay - By) / dx};
    double Fz[2] = {(Bz - X_BEARING_R * Az) / dx, (X_BEARING_F * Az - Bz) / dx};
    double Fx = ROTOR_MASS * a[CX];
    c->force[0] = Fy[0];
    c->force[1] = Fz[0];
    c->force[2] = Fy[1];
    c->force[3] = Fz[1];
    c->force[4] = Fx;

    /* Allocation (paper §3.7): the least magnet force of a bearing is the bias F0. */
    double F[8], g[8];
    for (int b = 0; b < 2; b++) {
        double f1 = F_BIAS + fmax(0.0, Fy[b] + fabs(Fz[b]) / SQRT3);
        F[3 * b + 0] = f1;
        F[3 * b + 1] = f1 - Fy[b] - Fz[b] / SQRT3;
        F[3 * b + 2] = f1 - Fy[b] + Fz[b] / SQRT3;
    }
    F[6] = F_BIAS + fmax(0.0, Fx);
    F[7] = F_BIAS + fmax(0.0, -Fx);
    magnet_gaps(c->est, g);

    /* Inverse force law i = g sqrt(F / mu), then the current loop to duties:
     *   u = R i_ref + L (i_ref - i_ref,prev) / T + kp (i_ref - i_pred),
     * L = 2 mu / g the coil's inductance at its gap (the feed-forward makes the current
     * follow a changing reference without waiting for an error), i_pred the current when this
     * duty takes effect: the measured one plus what the previous duty does to it during the
     * sample-to-effect delay tau (a Smith predictor for the coil). */
    double udc = c->udc > 5.0 ? c->udc : 5.0;
    double L0 = 2.0 * MU_MAG / AIR_GAP;
    for (int k = 0; k < 8; k++) {
        double i = g[k] * sqrt(fmax(F[k], 0.0) / MU_MAG);
        if (i > 0.95 * I_LIMIT)
            i = 0.95 * I_LIMIT;
        c->iref[k] = i;
        double L = 2.0 * MU_MAG / g[k];
        double i_pred = s->cur[k] + c->tau * (c->volt_prev[k] - R_COIL * s->cur[k]) / L;
        double v = R_COIL * i + L * (i - c->iref_prev[k]) / T + c->kp_cur * (L / L0) * (i - i_pred);
        c->duty[k] = fmin(fmax(v / udc, -1.0), 1.0);
        c->iref_prev[k] = i;
        c->volt_prev[k] = c->duty[k] * udc;
    }
}

#ifndef AMB_CTL_NO_MAIN
/* ------------------------------------------------------------------------------------------
 * The node: SocketCAN, E2E, the cycle, heartbeats, report
 * ------------------------------------------------------------------------------------------ */
static volatile sig_atomic_t g_stop;

static void on_signal(int sig)
{
    (void)sig;
    g_stop = 1;
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

struct rx_id {
    int seen;
    uint8_t last;
};

#define LAT_BINS 20000 /* 1 us bins up to 20 ms */

/* The bench bus (bus-ffi/include/amb_bus.h), loaded at run time so that the SocketCAN build
 * needs nothing else: the same kernel frame layout crosses it. */
struct amb_api {
    void *bus;
    int (*send)(void *bus, const uint8_t *frames, size_t len, size_t n);
    int (*recv)(void *bus, uint8_t *out, int64_t timeout_us, uint64_t *ts);
    void (*close)(void *bus);
};

struct node {
    int sock;
    struct amb_api amb; /* amb.bus set: frames go through it instead of sock */
    int fd_profile;
    double T;
    struct ctl ctl;
    struct rx_id rx[0x800];
    uint8_t hb_counter;
    double last_hb;             /* wall time of the last HB_CTL */
    double pending_since;       /* wall time a transition waits for a cycle */
    unsigned sets_since_hb;
    double last_sensor;         /* wall time of the last good sensor frame */
    double sensor_timeout;      /* s; 0: off */
    int timed_out;
    int plant_stopped;          /* HB_PLANT Stopping seen: the sensor watchdog rests */
    unsigned long session_sets; /* sets answered since the plant (re)appeared */
    /* classic sensor set assembly */
    unsigned cl_have;           /* bits 0..2: POS_A, POS_B, CUR_A since the previous trigger */
    struct sensor_set cl;
    unsigned drv_bridges, drv_fault;
    /* report */
    unsigned long bad_crc, repeated, lost, bad_format, sensor_timeouts, sets, write_errors;
    unsigned long lat_hist[LAT_BINS + 1];
    double lat_max;
    unsigned long over_period;
    const char *out;
};

static int send_frame(struct node *n, uint32_t id, uint8_t *data, int len, int fd)
{
    ssize_t w;
    if (fd) {
        struct canfd_frame f;
        memset(&f, 0, sizeof f);
        f.can_id = id;
        f.len = (uint8_t)len;
        f.flags = CANFD_BRS | CANFD_FDF;
        memcpy(f.data, data, (size_t)len);
        if (n->amb.bus)
            w = n->amb.send(n->amb.bus, (const uint8_t *)&f, CANFD_MTU, 1) ? -1 : (ssize_t)CANFD_MTU;
        else
            do
                w = write(n->sock, &f, CANFD_MTU);
            while (w < 0 && (errno == EINTR || errno == ENOBUFS || errno == EAGAIN) && !usleep(50));
        if (w != CANFD_MTU)
            goto fail;
    } else {
        struct can_frame f;
        memset(&f, 0, sizeof f);
        f.can_id = id;
        f.can_dlc = (uint8_t)len;
        memcpy(f.data, data, (size_t)len);
        if (n->amb.bus)
            w = n->amb.send(n->amb.bus, (const uint8_t *)&f, CAN_MTU, 1) ? -1 : (ssize_t)CAN_MTU;
        else
            do
                w = write(n->sock, &f, CAN_MTU);
            while (w < 0 && (errno == EINTR || errno == ENOBUFS || errno == EAGAIN) && !usleep(50));
        if (w != CAN_MTU)
            goto fail;
    }
    return 0;
fail:
    if (n->write_errors++ < 5)
        fprintf(stderr, "c-controller: write 0x%03X: %s\n", (unsigned)id, strerror(errno));
    return -1;
}

/* HB_CTL: State 16|8, Cause 24|8, Uptime 32|32 (0.001 s), own running counter. */
static void send_hb(struct node *n)
{
    uint8_t d[8] = {0};
    struct ctl *c = &n->ctl;
    d[1] = n->hb_counter++;
    d[2] = (uint8_t)c->state;
    d[3] = (uint8_t)c->cause;
    double up = (double)c->periods * n->T;
    put_scaled(d, 32, 32, up, 0.001, 0, 0xFFFFFFFFl);
    d[0] = e2e_crc(ID_HB_CTL, d, 8);
    send_frame(n, ID_HB_CTL, d, 8, 0);
    n->last_hb = now_s();
    n->sets_since_hb = 0;
    c->hb_pending = 0;
}

/* The duty set answering the sensor set with counter cnt. */
static void send_duties(struct node *n, uint8_t cnt, const double duty[8])
{
    if (n->fd_profile) {
        uint8_t d[20] = {0};
        d[1] = cnt;
        for (int k = 0; k < 8; k++)
            put_scaled(d, 16 + 16 * k, 16, duty[k], 5e-5, -20000, 20000);
        d[0] = e2e_crc(ID_FD_DUTY, d, 20);
        send_frame(n, ID_FD_DUTY, d, 20, 1);
    } else {
        for (int h = 0; h < 2; h++) {
            uint8_t d[8] = {0};
            d[1] = cnt;
            for (int k = 0; k < 4; k++)
                put_scaled(d, 16 + 12 * k, 12, duty[4 * h + k], 5e-4, -2000, 2000);
            uint32_t id = h ? ID_CL_DUTY_B : ID_CL_DUTY_A;
            d[0] = e2e_crc(id, d, 8);
            send_frame(n, id, d, 8, 0);
        }
    }
}

/* The cycle on a complete, new, valid sensor set read at wall time t_in. */
static void run_cycle(struct node *n, const struct sensor_set *s, double t_in)
{
    struct ctl *c = &n->ctl;
    int was_shutdown_exit = 0;
    ctl_cycle(c, s);
    if (c->hb_pending)
        send_hb(n); /* the transition's HB_CTL before the duty set */
    send_duties(n, s->counter, c->duty);
    double lat = now_s() - t_in;
    long bin = lround(lat * 1e6);
    if (bin < 0)
        bin = 0;
    if (bin > LAT_BINS)
        bin = LAT_BINS;
    n->lat_hist[bin]++;
    if (lat > n->lat_max)
        n->lat_max = lat;
    if (lat > n->T)
        n->over_period++;
    n->sets++;
    n->session_sets++;
    if (++n->sets_since_hb >= (n->fd_profile ? 400u : 100u))
        send_hb(n); /* periodic, after the duty set */
    if (c->shutdown && (c->state == ST_IDLE || c->state == ST_FAULT))
        was_shutdown_exit = 1;
    if (was_shutdown_exit)
        g_stop = 1;
}

/* Format, length, CRC, counter (docs/dut.md §2). Returns the counter step (1 next, >1 with
 * losses) or 0 when the frame is to be dropped. */
static int e2e_check(struct node *n, uint32_t id, const uint8_t *d, int len, int is_fd, int want_fd, int want_len)
{
    if (is_fd != want_fd || len != want_len) {
        n->bad_format++;
        return 0;
    }
    if (e2e_crc(id, d, (size_t)len) != d[0]) {
        n->bad_crc++;
        return 0;
    }
    struct rx_id *r = &n->rx[id];
    int step = 1;
    if (r->seen) {
        step = (uint8_t)(d[1] - r->last);
        if (step == 0) {
            n->repeated++;
            return 0;
        }
    }
    r->seen = 1;
    r->last = d[1];
    return step;
}

static void decode_fd_sens(const uint8_t *d, struct sensor_set *s)
{
    s->counter = d[1];
    for (int p = 0; p < 5; p++)
        s->pos[p] = 1e-7 * (double)get_signed(d, 16 + 16 * p, 16);
    s->valid = (int)get_bits(d, 111, 1);
    for (int k = 0; k < 8; k++)
        s->cur[k] = 5e-4 * (double)get_signed(d, 112 + 16 * k, 16);
    s->bridges = (unsigned)get_bits(d, 240, 8);
    s->drive_fault = (unsigned)get_bits(d, 248, 8);
}

/* A new plant after the previous one stopped (an external controller serving several runs):
 * its counters and the runner's start again from 0, and the machine is to start from Idle. */
static void new_session(struct node *n, uint8_t hb_plant_counter)
{
    struct ctl *c = &n->ctl;
    memset(n->rx, 0, sizeof n->rx);
    n->rx[ID_HB_PLANT].seen = 1;
    n->rx[ID_HB_PLANT].last = hb_plant_counter;
    n->cl_have = 0;
    n->session_sets = 0;
    n->plant_stopped = 0;
    c->e2e_run = 0;
    c->have_est = 0;
    c->shutdown = 0;
    if (c->state != ST_IDLE && c->state != ST_FAULT)
        ctl_set_state(c, ST_IDLE, CA_STARTUP);
    fprintf(stderr, "c-controller: a new plant on the bus: new E2E session, state %d\n", c->state);
}

static void on_frame(struct node *n, uint32_t id, const uint8_t *d, int len, int is_fd, double t_in)
{
    struct ctl *c = &n->ctl;
    int step;
    switch (id) {
    case ID_HOST_MODE:
        if (!(step = e2e_check(n, id, d, len, is_fd, 0, 8)))
            return;
        if (d[2] <= CMD_SHUTDOWN)
            ctl_command(c, d[2]);
        if (c->hb_pending)
            n->pending_since = t_in;
        if (c->shutdown && (c->state == ST_IDLE || c->state == ST_FAULT))
            g_stop = 1;
        return;
    case ID_HB_PLANT:
        if (!(step = e2e_check(n, id, d, len, is_fd, 0, 8)))
            return;
        if (d[2] == 4) /* Stopping: no more sensor sets, not a fault */
            n->plant_stopped = 1;
        if (d[2] == 1) { /* WaitingForController */
            if (n->session_sets && (n->plant_stopped || t_in - n->last_sensor > 0.5))
                new_session(n, d[1]);
            send_hb(n);
        }
        return;
    case ID_DRV_STATUS:
        if (!(step = e2e_check(n, id, d, len, is_fd, 0, 8)))
            return;
        n->drv_bridges = d[2];
        n->drv_fault = d[3];
        c->udc = 0.01 * (double)get_bits(d, 40, 16);
        return;
    case ID_FD_SENS:
        if (!n->fd_profile)
            return;
        if (!(step = e2e_check(n, id, d, len, is_fd, 1, 32)))
            return;
        n->last_sensor = t_in;
        n->plant_stopped = 0;
        if (step > 1) {
            n->lost += (unsigned long)(step - 1);
            ctl_lost(c, step - 1);
        }
        {
            struct sensor_set s;
            decode_fd_sens(d, &s);
            run_cycle(n, &s, t_in);
        }
        return;
    case ID_CL_SENS_POS_A:
    case ID_CL_SENS_POS_B:
    case ID_CL_SENS_CUR_A:
    case ID_CL_SENS_CUR_B:
        if (n->fd_profile)
            return;
        if (!(step = e2e_check(n, id, d, len, is_fd, 0, 8)))
            return;
        n->last_sensor = t_in;
        n->plant_stopped = 0;
        if (step > 1)
            n->lost += (unsigned long)(step - 1);
        if (id == ID_CL_SENS_POS_A) {
            for (int p = 0; p < 3; p++)
                n->cl.pos[p] = 1e-7 * (double)get_signed(d, 16 + 16 * p, 16);
            n->cl_have |= 1;
        } else if (id == ID_CL_SENS_POS_B) {
            n->cl.pos[3] = 1e-7 * (double)get_signed(d, 16, 16);
            n->cl.pos[4] = 1e-7 * (double)get_signed(d, 32, 16);
            n->cl.valid = (int)get_bits(d, 63, 1);
            n->cl_have |= 2;
        } else if (id == ID_CL_SENS_CUR_A) {
            for (int k = 0; k < 4; k++)
                n->cl.cur[k] = 4e-3 * (double)get_signed(d, 16 + 12 * k, 12);
            n->cl_have |= 4;
        } else {
            for (int k = 0; k < 4; k++)
                n->cl.cur[4 + k] = 4e-3 * (double)get_signed(d, 16 + 12 * k, 12);
            if (step > 1)
                ctl_lost(c, step - 1);
            int complete = n->cl_have == 7;
            n->cl_have = 0;
            if (!complete) {
                ctl_lost(c, 1);
                return;
            }
            n->cl.counter = d[1];
            n->cl.bridges = n->drv_bridges;
            n->cl.drive_fault = n->drv_fault;
            run_cycle(n, &n->cl, t_in);
        }
        return;
    default:
        return;
    }
}

static double lat_quantile(const struct node *n, double q)
{
    unsigned long total = 0, acc = 0;
    for (int b = 0; b <= LAT_BINS; b++)
        total += n->lat_hist[b];
    if (!total)
        return 0.0;
    unsigned long want = (unsigned long)ceil(q * (double)total);
    for (int b = 0; b <= LAT_BINS; b++) {
        acc += n->lat_hist[b];
        if (acc >= want)
            return b * 1e-6;
    }
    return LAT_BINS * 1e-6;
}

static void write_report(struct node *n)
{
    if (!n->out)
        return;
    char path[4096], tmp[4200];
    mkdir(n->out, 0777);
    snprintf(path, sizeof path, "%s/controller.json", n->out);
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    FILE *f = fopen(tmp, "w");
    if (!f) {
        fprintf(stderr, "c-controller: %s: %s\n", tmp, strerror(errno));
        return;
    }
    fprintf(f,
            "{\n  \"controller\": \"c-controller\",\n  \"profile\": \"%s\",\n"
            "  \"sets\": %lu,\n  \"bad_crc\": %lu,\n  \"repeated\": %lu,\n  \"lost\": %lu,\n"
            "  \"bad_format\": %lu,\n  \"sensor_timeouts\": %lu,\n"
            "  \"latency_p99_s\": %.9f,\n  \"latency_max_s\": %.9f,\n  \"latency_over_period\": %lu,\n"
            "  \"final_state\": %d\n}\n",
            n->fd_profile ? "fd" : "classic", n->sets, n->bad_crc, n->repeated, n->lost,
            n->bad_format, n->sensor_timeouts, lat_quantile(n, 0.99), n->lat_max, n->over_period,
            n->ctl.state);
    fclose(f);
    if (rename(tmp, path) != 0)
        fprintf(stderr, "c-controller: %s: %s\n", path, strerror(errno));
}

static int open_can(const char *iface)
{
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (s < 0) {
        perror("c-controller: socket(PF_CAN)");
        return -1;
    }
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    snprintf(ifr.ifr_name, IFNAMSIZ, "%s", iface);
    if (ioctl(s, SIOCGIFINDEX, &ifr) < 0) {
        fprintf(stderr, "c-controller: interface %s: %s\n", iface, strerror(errno));
        close(s);
        return -1;
    }
    int ifindex = ifr.ifr_ifindex;
    if (ioctl(s, SIOCGIFMTU, &ifr) == 0 && ifr.ifr_mtu != CANFD_MTU)
        fprintf(stderr, "c-controller: %s has mtu %d, FD frames need %d\n", iface, ifr.ifr_mtu,
                (int)CANFD_MTU);
    int on = 1;
    if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on) < 0) {
        perror("c-controller: CAN_RAW_FD_FRAMES");
        close(s);
        return -1;
    }
    /* Only the standard data frames this node reads. */
    static const uint32_t ids[] = {ID_HOST_MODE, ID_CL_SENS_POS_A, ID_CL_SENS_POS_B,
                                   ID_CL_SENS_CUR_A, ID_CL_SENS_CUR_B, ID_FD_SENS,
                                   ID_DRV_STATUS, ID_HB_PLANT};
    struct can_filter flt[sizeof ids / sizeof ids[0]];
    for (size_t i = 0; i < sizeof ids / sizeof ids[0]; i++) {
        flt[i].can_id = ids[i];
        flt[i].can_mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG;
    }
    if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, flt, sizeof flt) < 0)
        perror("c-controller: CAN_RAW_FILTER (receiving everything)");
    int rcvbuf = 1 << 20;
    setsockopt(s, SOL_SOCKET, SO_RCVBUF, &rcvbuf, sizeof rcvbuf);
    struct sockaddr_can addr;
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifindex;
    if (bind(s, (struct sockaddr *)&addr, sizeof addr) < 0) {
        perror("c-controller: bind");
        close(s);
        return -1;
    }
    return s;
}

/* The bench bus SPEC through libamb_bus.so ($AMB_BUS_LIB, else $AMB_HIL_LIB_DIR/libamb_bus.so,
 * which hil sets for a controller it starts, else the linker's path). 0 on success. */
static int open_amb(struct amb_api *a, const char *spec)
{
    char path[4096];
    const char *lib = getenv("AMB_BUS_LIB");
    const char *dir = getenv("AMB_HIL_LIB_DIR");
    if (!lib && dir) {
        snprintf(path, sizeof path, "%s/libamb_bus.so", dir);
        lib = path;
    }
    void *h = dlopen(lib ? lib : "libamb_bus.so", RTLD_NOW);
    if (!h) {
        fprintf(stderr, "c-controller: %s (set AMB_BUS_LIB or AMB_HIL_LIB_DIR)\n", dlerror());
        return -1;
    }
    void *(*open)(const char *, uint32_t) = (void *(*)(const char *, uint32_t))dlsym(h, "amb_bus_open");
    const char *(*err)(void) = (const char *(*)(void))dlsym(h, "amb_bus_last_error");
    a->send = (int (*)(void *, const uint8_t *, size_t, size_t))dlsym(h, "amb_bus_send");
    a->recv = (int (*)(void *, uint8_t *, int64_t, uint64_t *))dlsym(h, "amb_bus_recv");
    a->close = (void (*)(void *))dlsym(h, "amb_bus_close");
    if (!open || !err || !a->send || !a->recv || !a->close) {
        fprintf(stderr, "c-controller: libamb_bus.so lacks its functions\n");
        return -1;
    }
    /* 200 us of polling before a sleep: a lockstep plant answers within microseconds. */
    a->bus = open(spec, 200);
    if (!a->bus) {
        fprintf(stderr, "c-controller: %s\n", err());
        return -1;
    }
    return 0;
}

/* Read what is there (waiting up to 10 ms for the first) into on_frame. */
static void receive(struct node *n)
{
    for (int k = 0; k < 64 && !g_stop; k++) {
        struct canfd_frame f;
        ssize_t m;
        if (n->amb.bus) {
            m = n->amb.recv(n->amb.bus, (uint8_t *)&f, k == 0 ? 10000 : 0, NULL);
            if (m <= 0)
                return;
        } else {
            if (k == 0) {
                struct pollfd p = {.fd = n->sock, .events = POLLIN};
                int r = poll(&p, 1, 10);
                if (r < 0 && errno != EINTR)
                    perror("c-controller: poll");
                if (r <= 0 || !(p.revents & POLLIN))
                    return;
            }
            m = recv(n->sock, &f, sizeof f, MSG_DONTWAIT);
            if (m < 0)
                return;
        }
        double t = now_s();
        if (f.can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG))
            continue;
        if (m == CAN_MTU || m == CANFD_MTU)
            on_frame(n, f.can_id & CAN_SFF_MASK, f.data, f.len, m == CANFD_MTU, t);
    }
}

/* ------------------------------------------------------------------------------------------
 * Self-test against docs/dut.md's worked examples
 * ------------------------------------------------------------------------------------------ */
static int expect(const char *what, const uint8_t *got, const char *hex)
{
    uint8_t want[64];
    int n = 0;
    for (const char *p = hex; *p;) {
        if (*p == ' ') {
            p++;
            continue;
        }
        unsigned v;
        sscanf(p, "%2x", &v);
        want[n++] = (uint8_t)v;
        p += 2;
    }
    int ok = memcmp(got, want, (size_t)n) == 0;
    printf("%-28s %s\n", what, ok ? "ok" : "FAIL");
    if (!ok) {
        printf("  got ");
        for (int i = 0; i < n; i++)
            printf("%02X ", got[i]);
        printf("\n  want %s\n", hex);
    }
    return ok ? 0 : 1;
}

static int selftest(void)
{
    int bad = 0;
    const char *check = "123456789";
    uint8_t s = crc8_update(0xFF, (const uint8_t *)check, 9) ^ 0xFF;
    printf("%-28s %s (0x%02X)\n", "crc8 \"123456789\" = 0x4B", s == 0x4B ? "ok" : "FAIL", s);
    bad += s != 0x4B;

    /* Example 1: HB_CTL at start. */
    uint8_t hb[8] = {0, 0x00, 1, 9, 0, 0, 0, 0};
    hb[0] = e2e_crc(ID_HB_CTL, hb, 8);
    bad += expect("example 1 HB_CTL", hb, "F4 00 01 09 00 00 00 00");

    /* Example 2: FD_SENS decode and the FD_DUTY answer. */
    static const uint8_t sens[32] = {0x01, 0x05, 0x0A, 0x00, 0xEC, 0xFF, 0x1E, 0x00, 0xD8, 0xFF, 0x32,
                                     0x00, 0xE1, 0x90, 0x1C, 0x11, 0x38, 0x09, 0x38, 0x09, 0x1C, 0x11,
                                     0x38, 0x09, 0x38, 0x09, 0xE8, 0x03, 0x18, 0xFC, 0xFF, 0x00};
    int crc_ok = e2e_crc(ID_FD_SENS, sens, 32) == sens[0];
    printf("%-28s %s\n", "example 2 FD_SENS crc", crc_ok ? "ok" : "FAIL");
    bad += !crc_ok;
    struct sensor_set ss;
    decode_fd_sens(sens, &ss);
    int dec_ok = fabs(ss.pos[0] - 10e-7) < 1e-12 && fabs(ss.pos[1] + 20e-7) < 1e-12 &&
                 fabs(ss.pos[4] - 50e-7) < 1e-12 && get_bits(sens, 96, 14) == 4321 &&
                 ss.valid == 1 && get_bits(sens, 110, 1) == 0 && fabs(ss.cur[0] - 2.19) < 1e-9 &&
                 fabs(ss.cur[1] - 1.18) < 1e-9 && fabs(ss.cur[6] - 0.5) < 1e-9 &&
                 fabs(ss.cur[7] + 0.5) < 1e-9 && ss.bridges == 0xFF && ss.drive_fault == 0;
    printf("%-28s %s\n", "example 2 FD_SENS decode", dec_ok ? "ok" : "FAIL");
    bad += !dec_ok;
    const double duty[8] = {0.1, -0.2, 0.5, -1, 0, 0.25, -0.25, 1};
    uint8_t fd[20] = {0};
    fd[1] = 0x05;
    for (int k = 0; k < 8; k++)
        put_scaled(fd, 16 + 16 * k, 16, duty[k], 5e-5, -20000, 20000);
    fd[0] = e2e_crc(ID_FD_DUTY, fd, 20);
    bad += expect("example 2 FD_DUTY", fd, "82 05 D0 07 60 F0 10 27 E0 B1 00 00 88 13 78 EC 20 4E 00 00");
    uint8_t z[20] = {0};
    z[1] = 0x05;
    z[0] = e2e_crc(ID_FD_DUTY, z, 20);
    bad += expect("example 2 FD_DUTY idle", z, "C5 05 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00");

    /* Example 3: classic 12-bit packing. */
    uint8_t a[8] = {0};
    a[1] = 0x2A;
    for (int k = 0; k < 4; k++)
        put_scaled(a, 16 + 12 * k, 12, duty[k], 5e-4, -2000, 2000);
    a[0] = e2e_crc(ID_CL_DUTY_A, a, 8);
    bad += expect("example 3 CL_DUTY_A", a, "82 2A C8 00 E7 E8 03 83");
    uint8_t za[8] = {0, 0x05}, zb[8] = {0, 0x05};
    za[0] = e2e_crc(ID_CL_DUTY_A, za, 8);
    zb[0] = e2e_crc(ID_CL_DUTY_B, zb, 8);
    bad += expect("example 3 CL_DUTY_A zero", za, "1D 05 00 00 00 00 00 00");
    bad += expect("example 3 CL_DUTY_B zero", zb, "78 05 00 00 00 00 00 00");
    int neg = get_signed(a, 28, 12) == -400 && get_signed(a, 52, 12) == -2000;
    printf("%-28s %s\n", "example 3 12-bit decode", neg ? "ok" : "FAIL");
    bad += !neg;

    /* First Levitate of a run (§4). */
    uint8_t lev[8] = {0, 0, 1, 0, 0, 0, 0, 0};
    lev[0] = e2e_crc(ID_HOST_MODE, lev, 8);
    bad += expect("first Levitate HOST_MODE", lev, "C5 00 01 00 00 00 00 00");
    printf("%s\n", bad ? "SELFTEST FAILED" : "selftest passed");
    return bad ? 1 : 0;
}

static void usage(void)
{
    fprintf(stderr, "usage: controller --iface IFACE|--bus SPEC [--profile fd|classic] [--out DIR]\n"
                    "                  [--clock lockstep|realtime] [--sensor-timeout-ms N]\n"
                    "       controller --selftest\n");
}

int main(int argc, char **argv)
{
    static struct node n; /* large (latency histogram): not on the stack */
    const char *iface = NULL, *bus = NULL, *profile = "fd";
    double timeout_ms = 1000.0;
    crc_init();
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(a, "--selftest"))
            return selftest();
        if (!v) {
            usage();
            return 2;
        }
        if (!strcmp(a, "--iface"))
            iface = v;
        else if (!strcmp(a, "--bus"))
            bus = v;
        else if (!strcmp(a, "--profile"))
            profile = v;
        else if (!strcmp(a, "--out"))
            n.out = v;
        else if (!strcmp(a, "--clock"))
            timeout_ms = strcmp(v, "lockstep") ? 200.0 : 60000.0; /* as the runner sets the built-in */
        else if (!strcmp(a, "--sensor-timeout-ms"))
            timeout_ms = atof(v);
        else {
            usage();
            return 2;
        }
        i++;
    }
    if (!iface == !bus || (strcmp(profile, "fd") && strcmp(profile, "classic"))) {
        usage();
        return 2;
    }
    n.fd_profile = !strcmp(profile, "fd");
    n.T = n.fd_profile ? 250e-6 : 1e-3;
    n.sensor_timeout = timeout_ms * 1e-3;
    ctl_init(&n.ctl, n.T);

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal; /* no SA_RESTART: poll returns EINTR */
    sigemptyset(&sa.sa_mask);
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);

    n.sock = -1;
    if (bus ? open_amb(&n.amb, bus) : (n.sock = open_can(iface)) < 0)
        return 1;
    fprintf(stderr, "c-controller: %s, profile %s, period %.0f us, sensor timeout %.0f ms\n",
            bus ? bus : iface, profile, n.T * 1e6, timeout_ms);
    send_hb(&n); /* Idle, Startup: on the bus */
    n.last_sensor = now_s();

    while (!g_stop) {
        receive(&n);
        double t = now_s();
        struct ctl *c = &n.ctl;
        /* A transition without a cycle to carry it: HB_CTL alone after 100 ms. */
        if (c->hb_pending && t - n.pending_since >= 0.1)
            send_hb(&n);
        /* At least every 100 ms. */
        if (t - n.last_hb >= 0.1)
            send_hb(&n);
        /* Sensor watchdog while levitating (wall clock). */
        if (n.sensor_timeout > 0 && levitating(c->state) && !n.plant_stopped &&
            t - n.last_sensor > n.sensor_timeout) {
            if (!n.timed_out) {
                n.sensor_timeouts++;
                go_fault(c, CA_SENSOR_TIMEOUT);
                send_hb(&n);
            }
            n.timed_out = 1;
        } else {
            n.timed_out = 0;
        }
    }
    send_hb(&n); /* the last one */
    write_report(&n);
    if (n.amb.bus)
        n.amb.close(n.amb.bus);
    else
        close(n.sock);
    fprintf(stderr, "c-controller: exit: %lu sets, %lu bad crc, %lu repeated, %lu lost, state %d\n",
            n.sets, n.bad_crc, n.repeated, n.lost, n.ctl.state);
    return 0;
}
#endif /* AMB_CTL_NO_MAIN */
