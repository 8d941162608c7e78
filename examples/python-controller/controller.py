#!/usr/bin/env python3
"""A foreign hover controller for the amb-hil bench, written from docs/dut.md only.

It joins a bench bus through python-can (interface ``amb``), decodes and encodes frames with
cantools and ``can-protocol/amb.dbc``, checks and writes the E2E protection itself
(CRC-8/SAE-J1850 over the data id and payload bytes 1..n, running counters), runs the
controller states of docs/dut.md §3 (Idle, LiftOff, Hover, Landing, Fault; tracking commands
are acknowledged but not executed: this controller only hovers) and answers every complete,
new, CRC-valid sensor set with exactly one duty set echoing its counter.

Control law (per period T):
  * pose (y, z, psi, theta, x) from the four radial probes (two planes) and the axial probe;
  * per axis an observer (pose, rate, acceleration disturbance; triple pole) driven by the
    acceleration the measured coil currents make through the force law at the measured gaps;
  * per axis a PD with the error poles (s + lam)^2 (the paper's eqs. 13-14) on the observer's
    pose predicted over the loop delay, plus the reference's acceleration, minus the estimated
    disturbance, gives a demanded acceleration;
  * the rigid-body inverse F = M^-1 (a - g_vec) turns the accelerations into bearing forces;
  * the paper's allocation (least magnet at the bias force F0) splits each radial bearing's
    (Fy, Fz) onto its three magnets, the axial force onto the opposing pair;
  * the inverse force law i = g sqrt(F / mu) at the estimated gaps gives current references;
  * a P current loop with resistive and inductive feed-forward, on the measured current
    predicted over the loop delay, gives the duties:
    d = (R i_ref + L (i_ref - i_ref_prev)/T + L w_c (i_ref - i_pred)) / U_dc.

Nothing here is taken from the bench's own controller; the machine data come from the
spindle file (``spindle/nominal.toml``), never from the plant's telemetry.
"""

import argparse
import array
import json
import math
import os
import signal
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_DBC = os.path.normpath(os.path.join(HERE, "..", "..", "can-protocol", "amb.dbc"))
DEFAULT_SPINDLE = os.path.normpath(os.path.join(HERE, "..", "..", "spindle", "nominal.toml"))

G = 9.81
SQRT3 = math.sqrt(3.0)

# States (HB_CTL.State, TEL_CTL.CtlState) and causes (HB_CTL.Cause), docs/dut.md §3, §5.
INIT, IDLE, LIFTOFF, HOVER, TRACKING, LANDING, FAULT = range(7)
STATE_NAMES = ["Init", "Idle", "LiftOff", "Hover", "Tracking", "Landing", "Fault"]
C_NONE, C_HOST, C_LIFTOFF_DONE, C_LANDING_DONE, C_SENSOR_TIMEOUT, C_E2E, C_IMPLAUSIBLE, \
    C_LIMIT, C_DRIVE, C_STARTUP = range(10)
CAUSE_NAMES = ["None", "HostCommand", "LiftOffDone", "LandingDone", "SensorTimeout",
               "E2EError", "Implausible", "LimitExceeded", "DriveFault", "Startup"]
LEVITATING = (LIFTOFF, HOVER, TRACKING, LANDING)

# HOST_MODE commands.
CMD_NOP, CMD_LEVITATE, CMD_LAND, CMD_TRACK_ON, CMD_TRACK_OFF, CMD_RESET, CMD_SHUTDOWN = range(7)

# CAN ids (docs/dut.md §1).
ID_HOST_MODE, ID_HOST_SPEED, ID_HOST_TRAJ, ID_HOST_COMP, ID_HOST_CUT = 0x050, 0x051, 0x052, 0x053, 0x055
ID_CL_DUTY_A, ID_CL_DUTY_B, ID_FD_DUTY = 0x0A0, 0x0A1, 0x0B0
ID_CL_POS_A, ID_CL_POS_B, ID_CL_CUR_A, ID_CL_CUR_B = 0x100, 0x101, 0x102, 0x103
ID_FD_SENS, ID_DRV_STATUS = 0x120, 0x180
ID_TEL_CTL = 0x310
ID_HB_HOST, ID_HB_PLANT, ID_HB_CTL = 0x700, 0x701, 0x702


def log(*a):
    print("[pyctl %.3f]" % time.monotonic(), *a, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# E2E protection (docs/dut.md §2)

def _crc_table():
    t = []
    for b in range(256):
        s = b
        for _ in range(8):
            s = ((s << 1) ^ 0x1D) & 0xFF if s & 0x80 else (s << 1) & 0xFF
        t.append(s)
    return bytes(t)


CRC_TABLE = _crc_table()


def crc8(data, s=0xFF):
    """CRC-8/SAE-J1850 register update (poly 0x1D, not reflected), without the final xor."""
    t = CRC_TABLE
    for b in data:
        s = t[s ^ b]
    return s


def e2e_crc(can_id, payload):
    """The E2E_CRC byte of a frame: over E2EDataId (0x1000 + id, low byte first), then
    payload bytes 1..n (byte 0 ignored)."""
    did = 0x1000 + can_id
    s = CRC_TABLE[0xFF ^ (did & 0xFF)]
    s = CRC_TABLE[s ^ (did >> 8)]
    t = CRC_TABLE
    for b in memoryview(payload)[1:]:
        s = t[s ^ b]
    return s ^ 0xFF


def protect(can_id, buf, counter):
    """Write the counter into byte 1, then the CRC into byte 0 (buf: a bytearray)."""
    buf[1] = counter & 0xFF
    buf[0] = e2e_crc(can_id, buf)
    return buf


def round_away(v):
    """Nearest integer, ties away from zero (docs/dut.md §1)."""
    return int(math.floor(v + 0.5)) if v >= 0 else -int(math.floor(-v + 0.5))


# --------------------------------------------------------------------------------------------
# Machine data (spindle file)

class Spindle:
    """The nominal machine: the keys of spindle/nominal.toml, in SI units."""

    def __init__(self, path):
        try:
            import tomllib
        except ImportError:  # Python < 3.11
            import tomli as tomllib
        with open(path, "rb") as f:
            d = tomllib.load(f)
        r, lay, rb, ab = d["rotor"], d["layout"], d["radial_bearing"], d["axial_bearing"]
        self.m = float(r["mass_kg"])
        self.j2 = float(r["transverse_inertia_kg_m2"])
        self.lf = float(lay["front_bearing_x_m"])          # +l_f
        self.lr = -float(lay["rear_bearing_x_m"])          # l_r > 0
        self.sf = float(lay["front_sensor_x_m"])
        self.sr = float(lay["rear_sensor_x_m"])
        self.angles = [math.radians(a) for a in rb["magnet_angles_deg"]]
        self.s_rad = float(rb["air_gap_mm"]) * 1e-3
        self.mu_rad = float(rb["mu_n_m2_per_a2"])
        self.r_rad = float(rb["resistance_ohm"])
        self.lleak_rad = float(rb.get("leakage_inductance_mh", 0.0)) * 1e-3
        self.f0_rad = float(rb["bias_force_n"])
        self.s_ax = float(ab["air_gap_mm"]) * 1e-3
        self.mu_ax = float(ab["mu_n_m2_per_a2"])
        self.r_ax = float(ab["resistance_ohm"])
        self.lleak_ax = float(ab.get("leakage_inductance_mh", 0.0)) * 1e-3
        self.f0_ax = float(ab["bias_force_n"])
        dr = d["drive"]
        self.udc = float(dr["dc_link_v"])
        self.ilim = float(dr["current_limit_a"])
        bb = d["backup_bearing"]
        self.c_rad = float(bb["radial_clearance_mm"]) * 1e-3
        self.c_ax = float(bb["axial_clearance_mm"]) * 1e-3
        se = d["sensors"]
        self.probe_range = float(se["range_mm"]) * 1e-3
        self.probe_res = float(se["resolution_um"]) * 1e-6


# --------------------------------------------------------------------------------------------
# The control law

class Law:
    """Pose observer, PD per axis with disturbance compensation, rigid inverse, allocation,
    inverse force law, current loop.

    ``step(pos, cur, udc, ref)`` returns the 8 duties; ``pos``: the five probe readings (m),
    ``cur``: the eight measured coil currents (A), ``ref``: (r, dr, ddr) per axis, axes in the
    order y, z, psi, theta, x.
    """

    def __init__(self, sp, period, profile, gains=None):
        self.sp = sp
        self.T = period
        g = dict(DEFAULT_GAINS[profile])
        if gains:
            g.update(gains)
        self.g = g
        # PD per axis, error poles (s + lam)^2: kp = lam^2, kd = 2 lam (paper eqs. 13-14).
        lams = [2 * math.pi * g[k] for k in ("f_radial", "f_radial", "f_tilt", "f_tilt", "f_axial")]
        self.k = [(lam * lam, 2 * lam) for lam in lams]
        # Observer per axis: position, rate and an acceleration disturbance, driven by the
        # acceleration of the forces the measured coil currents make; triple pole at f_obs.
        T = period
        pz = math.exp(-2 * math.pi * g["f_obs"] * T)
        q = 1.0 - pz
        l1, l2, l3 = 3 * q, (3 * q * q - q ** 3 / 2) / T, q ** 3 / (T * T)
        # Current-estimator form: L_c = A^-1 L_p.
        self.obs = (l1 - T * l2 + T * T / 2 * l3, l2 - T * l3, l3)
        self.d_lim = g["d_lim"]
        self.use_d = g["dist_comp"]
        self.tau_pose = g["tau_pose"]
        # Current loop.
        self.wc = 2 * math.pi * g["f_current"]
        self.ff_ind = g["ff_inductive"]
        self.tau_pred = g["tau_pred"]
        self.gmin_rad = 0.05 * sp.s_rad
        self.gmin_ax = 0.05 * sp.s_ax
        # Magnet directions n_k = (cos a, -sin a).
        self.nk = [(math.cos(a), -math.sin(a)) for a in sp.angles]
        self.q = [0.0] * 5
        self.reset()

    def reset(self):
        self.p_prev = None
        self.xh = [0.0] * 5       # observer: pose
        self.vh = [0.0] * 5       # rate
        self.dh = [0.0] * 5       # acceleration disturbance
        self.a_prev = [0.0] * 5
        self.iref = [0.0] * 8
        self.iref_prev = [0.0] * 8
        self.u_prev = [0.0] * 8
        self.force = [0.0] * 5
        self.gaps = [self.sp.s_rad] * 6 + [self.sp.s_ax] * 2
        self.integrate = True

    def pose(self, pos):
        """Pose (y, z, psi, theta, x) from the probes: y(a) = y + a theta, z(a) = z - a psi."""
        sp = self.sp
        yf, zf, yr, zr, xa = pos
        d = sp.sf - sp.sr
        th = (yf - yr) / d
        ps = -(zf - zr) / d
        return (yf - sp.sf * th, zf + sp.sf * ps, ps, th, xa)

    def estimate(self, pos, steps=1):
        """The raw pose only (Idle, Fault)."""
        q = self.pose(pos)
        self.q = list(q)
        return q

    def gaps_at(self, q, out):
        sp = self.sp
        y, z, ps, th, x = q
        s, gmin, nk = sp.s_rad, self.gmin_rad, self.nk
        for j, aj in enumerate((sp.lf, -sp.lr)):
            ya = y + (aj - x) * th
            za = z - (aj - x) * ps
            for k in range(3):
                c, sn = nk[k]
                gk = s - (c * ya + sn * za)
                out[3 * j + k] = gk if gk > gmin else gmin
        g7, g8 = sp.s_ax - x, sp.s_ax + x
        out[6] = g7 if g7 > self.gmin_ax else self.gmin_ax
        out[7] = g8 if g8 > self.gmin_ax else self.gmin_ax
        return out

    def accel_of_currents(self, cur, gaps):
        """Accelerations (y, z, psi, theta, x) the magnets make with these currents."""
        sp = self.sp
        mu = sp.mu_rad
        nk = self.nk
        fb = []
        for j in range(2):
            fy = fz = 0.0
            for k in range(3):
                i, gk = cur[3 * j + k], gaps[3 * j + k]
                f = mu * i * i / (gk * gk)
                fy += f * nk[k][0]
                fz += f * nk[k][1]
            fb.append((fy, fz))
        (fyf, fzf), (fyr, fzr) = fb
        m, j2, lf, lr = sp.m, sp.j2, sp.lf, sp.lr
        f7 = sp.mu_ax * cur[6] * cur[6] / (gaps[6] * gaps[6])
        f8 = sp.mu_ax * cur[7] * cur[7] / (gaps[7] * gaps[7])
        return [(fyf + fyr) / m - G, (fzf + fzr) / m, (-lf * fzf + lr * fzr) / j2,
                (lf * fyf - lr * fyr) / j2, (f7 - f8) / m]

    def observe(self, pos, cur, steps):
        z = self.pose(pos)
        gaps = self.gaps_at(z, [0.0] * 8)
        a_now = self.accel_of_currents(cur, gaps)
        xh, vh, dh = self.xh, self.vh, self.dh
        if self.p_prev is None:
            for k in range(5):
                xh[k], vh[k], dh[k] = z[k], 0.0, 0.0
        else:
            c1, c2, c3 = self.obs
            dt = self.T * steps
            ap = self.a_prev
            lim = self.d_lim
            for k in range(5):
                ak = (ap[k] + a_now[k]) * 0.5
                xb = xh[k] + dt * vh[k] + dt * dt * ((2 * ap[k] + a_now[k]) / 6.0 + 0.5 * dh[k])
                vb = vh[k] + dt * (ak + dh[k])
                r = z[k] - xb
                xh[k] = xb + c1 * r
                vh[k] = vb + c2 * r
                d = dh[k] + c3 * r
                lk = lim if k < 2 or k == 4 else lim / 0.2
                dh[k] = lk if d > lk else (-lk if d < -lk else d)
        self.p_prev = z
        self.a_prev = a_now
        self.q = list(xh)
        return a_now

    def step(self, pos, cur, udc, ref, steps=1):
        sp = self.sp
        a_now = self.observe(pos, cur, steps)
        xh, vh, dh = self.xh, self.vh, self.dh
        tp = self.tau_pose
        a = [0.0] * 5
        for k in range(5):
            kp, kd = self.k[k]
            r, dr, ddr = ref[k]
            # The pose when the new duties take effect (the observer's prediction).
            acc = a_now[k] + dh[k]
            xk = xh[k] + tp * vh[k] + 0.5 * tp * tp * acc
            vk = vh[k] + tp * acc
            a[k] = ddr - kp * (xk - r) - kd * (vk - dr) - (dh[k] if self.use_d else 0.0)
        ay, az, aps, ath, ax = a
        m, j2, lf, lr = sp.m, sp.j2, sp.lf, sp.lr
        l = lf + lr
        fyf = (lr * m * (ay + G) + j2 * ath) / l
        fyr = (lf * m * (ay + G) - j2 * ath) / l
        fzf = (lr * m * az - j2 * aps) / l
        fzr = (lf * m * az + j2 * aps) / l
        fx = m * ax
        self.force = [fyf, fzf, fyr, fzr, fx]
        gaps = self.gaps_at(xh, self.gaps)
        iref = self.iref
        F0, mu, ilim = sp.f0_rad, sp.mu_rad, sp.ilim
        for j, (fy, fz) in enumerate(((fyf, fzf), (fyr, fzr))):
            # Allocation (paper §3.7, corrected branch): the least magnet at F0.
            f1 = F0 + max(0.0, fy + abs(fz) / SQRT3)
            f2 = f1 - fy - fz / SQRT3
            f3 = f1 - fy + fz / SQRT3
            for k, f in enumerate((f1, f2, f3)):
                idx = 3 * j + k
                i = gaps[idx] * math.sqrt(max(f, 0.0) / mu)
                iref[idx] = i if i < ilim else ilim
        f7 = sp.f0_ax + max(0.0, fx)
        f8 = sp.f0_ax + max(0.0, -fx)
        for idx, f in ((6, f7), (7, f8)):
            i = gaps[idx] * math.sqrt(f / sp.mu_ax)
            iref[idx] = i if i < ilim else ilim
        return self.current_loop(cur, udc)

    def current_loop(self, cur, udc):
        sp = self.sp
        T = self.T
        iref, iprev, uprev = self.iref, self.iref_prev, self.u_prev
        duties = [0.0] * 8
        wc = self.wc
        ffi = self.ff_ind
        tp = self.tau_pred
        for k in range(8):
            if k < 6:
                R, Lk = sp.r_rad, 2 * sp.mu_rad / self.gaps[k] + sp.lleak_rad
            else:
                R, Lk = sp.r_ax, 2 * sp.mu_ax / self.gaps[k] + sp.lleak_ax
            i = cur[k]
            if tp > 0.0:
                # The current when this duty takes effect, from the duty still applied.
                i = i + tp * (uprev[k] - R * i) / Lk
            u = R * iref[k] + Lk * wc * (iref[k] - i)
            if ffi:
                u += ffi * Lk * (iref[k] - iprev[k]) / T
            d = u / udc
            if d > 1.0:
                d = 1.0
            elif d < -1.0:
                d = -1.0
            duties[k] = d
            uprev[k] = d * udc
            iprev[k] = iref[k]
        return duties

    def idle(self):
        """Zero duties; the loop's memory is cleared for the next lift-off."""
        self.reset()
        return [0.0] * 8


# Gains per profile: pole frequencies in Hz, the disturbance limit in m/s^2 (rad/s^2 × 0.2 m),
# tau_*: loop delays the pose and the current are predicted over, s. Tuned on the nominal
# spindle with an offline model of docs/architecture.md §6.
DEFAULT_GAINS = {
    "fd": dict(f_radial=60.0, f_tilt=60.0, f_axial=60.0, f_obs=150.0, d_lim=20.0, dist_comp=1.0,
               tau_pose=205.6e-6, f_current=250.0, ff_inductive=1.0, tau_pred=205.6e-6),
    "classic": dict(f_radial=20.0, f_tilt=20.0, f_axial=20.0, f_obs=50.0, d_lim=20.0, dist_comp=1.0,
                    tau_pose=830e-6, f_current=120.0, ff_inductive=1.0, tau_pred=830e-6),
}


def raised_cosine(t, tr):
    """s, ds/dt, d2s/dt2 of the ramp 0.5 (1 - cos(pi t / tr)), 0 <= t <= tr."""
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    if t >= tr:
        return 1.0, 0.0, 0.0
    w = math.pi / tr
    return 0.5 * (1 - math.cos(w * t)), 0.5 * w * math.sin(w * t), 0.5 * w * w * math.cos(w * t)


# --------------------------------------------------------------------------------------------
# The controller: states, supervision, frames

class Controller:
    def __init__(self, args):
        import cantools

        self.args = args
        self.profile = args.profile
        self.fd = args.profile == "fd"
        self.T = 250e-6 if self.fd else 1e-3
        self.sp = Spindle(args.spindle)
        self.law = Law(self.sp, self.T, args.profile)
        self.db = cantools.database.load_file(args.dbc)
        db = self.db
        self.msg = {m.frame_id: m for m in db.messages}
        # Expected (is_fd, length) of every frame the DUT reads, from the DBC.
        reads = [ID_HOST_MODE, ID_HOST_SPEED, ID_HOST_TRAJ, ID_HOST_COMP, ID_HOST_CUT,
                 ID_HB_HOST, ID_HB_PLANT, ID_DRV_STATUS]
        reads += [ID_FD_SENS] if self.fd else [ID_CL_POS_A, ID_CL_POS_B, ID_CL_CUR_A, ID_CL_CUR_B]
        self.expect = {i: (bool(self.msg[i].is_fd), self.msg[i].length) for i in reads}
        for i in reads:
            did = self.msg[i].dbc.attributes["E2EDataId"].value if self.msg[i].dbc else None
            assert did in (None, 0x1000 + i), (hex(i), did)
        self.sensor_ids = {ID_FD_SENS} if self.fd else {ID_CL_POS_A, ID_CL_POS_B, ID_CL_CUR_A, ID_CL_CUR_B}
        self.trigger = ID_FD_SENS if self.fd else ID_CL_CUR_B
        self.last_ctr = {}
        # Report counters (docs/dut.md §5).
        self.bad_crc = 0
        self.repeated = 0
        self.lost = 0
        self.bad_format = 0
        self.sensor_timeouts = 0
        self.lat = array.array("d")
        self.lat_over = 0
        # Output messages, pre-made.
        import can
        self.can = can
        self.m_duty = [self.msg[ID_FD_DUTY]] if self.fd else [self.msg[ID_CL_DUTY_A], self.msg[ID_CL_DUTY_B]]
        self.m_hb = self.msg[ID_HB_CTL]
        self.m_tel = self.msg[ID_TEL_CTL]
        self.hb_ctr = 0
        self.tel_ctr = 0
        self.duty_scale = [1.0 / s.scale for s in self.m_duty[0].signals if s.name.startswith("Duty")][0]
        self.duty_rawmax = int(round(1.0 * self.duty_scale))
        self.duty_names = [["Duty%d" % k for k in range(1, 9)]] if self.fd else \
            [["Duty%d" % k for k in range(1, 5)], ["Duty%d" % k for k in range(5, 9)]]
        # Per TEL_CTL signal: 1/scale and the range values are limited to (docs/dut.md §1).
        self.tel_conv = {s.name: (1.0 / s.scale,
                                  s.minimum if s.minimum is not None else -1e300,
                                  s.maximum if s.maximum is not None else 1e300)
                         for s in self.m_tel.signals}
        # State.
        self.state = IDLE
        self.cause = C_STARTUP
        self.fault_landing = None      # the cause a landing ends in Fault with
        self.t_state = 0.0             # simulated time (periods × T) of the state's entry
        self.periods = 0               # control periods run (counter steps)
        self.sets_answered = 0
        self.sets_complete = 0
        self.ref0 = [0.0] * 5
        self.ref_now = [(0.0, 0.0, 0.0)] * 5
        self.ramp = 0.3
        self.hb_pending = True         # HB_CTL of a transition, sent with the next cycle
        self.hb_pending_wall = time.monotonic()
        self.last_hb_wall = 0.0
        self.last_set_wall = None
        self.stopping = False
        self.shutdown_req = False
        self.exit_now = False
        self.udc = self.sp.udc
        self.bridge_enable = 0xFF
        self.drive_fault = 0
        # Supervision memory.
        self.unusable_run = 0
        self.prev_pos = None
        self.same_count = [0] * 5
        self.cur_bad = 0
        # Classic sensor-set assembly: frames good since the previous trigger.
        self.cl_have = {}
        self.cl_pos_a = None
        self.cl_pos_b = None
        self.cl_cur_a = None
        # Clock/sensor timeout.
        if args.sensor_timeout_ms is not None:
            self.sensor_timeout = args.sensor_timeout_ms / 1e3
        else:
            self.sensor_timeout = 60.0 if args.clock == "lockstep" else 0.2
        self.bus = None

    # ---- state machine ------------------------------------------------------------------------

    def t_sim(self):
        return self.periods * self.T

    def goto(self, state, cause):
        if state == self.state and cause == self.cause:
            return
        log("state %s -> %s (%s) at t=%.4f s" % (STATE_NAMES[self.state], STATE_NAMES[state],
                                                 CAUSE_NAMES[cause], self.t_sim()))
        self.state = state
        self.cause = cause
        self.t_state = self.t_sim()
        if not self.hb_pending:
            self.hb_pending = True
            self.hb_pending_wall = time.monotonic()
        if state == LIFTOFF:
            self.law.reset()
            self.ref0 = None   # taken from the first estimate in LiftOff
            self.cur_bad = 0
            self.prev_pos = None
            self.same_count = [0] * 5
        elif state == LANDING:
            # Ramp from the present reference (or the estimate) to the landing pose.
            self.ref0 = [r[0] for r in self.ref_now]
        elif state in (IDLE, FAULT):
            self.fault_landing = None if state == IDLE else self.fault_landing
            self.law.reset()
        if state in (IDLE, FAULT) and self.shutdown_req:
            self.exit_now = True

    def fault(self, cause, land):
        """Supervisor's reaction: Fault at once, or a landing that ends in Fault."""
        if self.state == FAULT:
            return
        if land and self.state in (LIFTOFF, HOVER, TRACKING):
            self.fault_landing = cause
            self.goto(LANDING, cause)
        elif land and self.state == LANDING:
            if self.fault_landing is None:
                self.fault_landing = cause
        else:
            self.goto(FAULT, cause)

    def host_mode(self, cmd, sig):
        st = self.state
        if cmd == CMD_LEVITATE:
            if st == IDLE:
                rt = sig.get("RampTime", 0.0)
                self.ramp = rt if rt > 0 else 0.3
                self.goto(LIFTOFF, C_HOST)
            else:
                log("Levitate ignored in", STATE_NAMES[st])
        elif cmd == CMD_LAND:
            if st in (LIFTOFF, HOVER, TRACKING):
                rt = sig.get("RampTime", 0.0)
                self.ramp = rt if rt > 0 else 0.3
                self.goto(LANDING, C_HOST)
            elif st == LANDING:
                pass  # landing already (a fault's landing ignores it)
        elif cmd == CMD_TRACK_ON:
            if st in (HOVER, TRACKING):
                log("TrackOn acknowledged: this controller only hovers, it stays in",
                    STATE_NAMES[st])
        elif cmd == CMD_TRACK_OFF:
            pass
        elif cmd == CMD_RESET:
            if st == FAULT:
                self.goto(IDLE, C_HOST)
        elif cmd == CMD_SHUTDOWN:
            self.shutdown_req = True
            if st in (LIFTOFF, HOVER, TRACKING):
                self.ramp = 0.3
                self.goto(LANDING, C_HOST)
            elif st in (IDLE, FAULT, INIT):
                self.exit_now = True

    def references(self):
        """(r, dr, ddr) per axis (y, z, psi, theta, x) in the present state."""
        st = self.state
        t = self.t_sim() - self.t_state
        if st == LIFTOFF or st == LANDING:
            if self.ref0 is None:
                self.ref0 = list(self.law.q)
            if st == LIFTOFF:
                target = (0.0, 0.0, 0.0, 0.0, 0.0)
            else:
                target = (-self.sp.c_rad - 5e-6, 0.0, 0.0, 0.0, 0.0)
            s, ds, dds = raised_cosine(t, self.ramp)
            refs = []
            for k in range(5):
                d = target[k] - self.ref0[k]
                refs.append((self.ref0[k] + s * d, ds * d, dds * d))
            return refs
        return [(0.0, 0.0, 0.0)] * 5

    def supervise_set(self, pos, valid, cur):
        """Checks on a complete set, while levitating."""
        st = self.state
        if st not in LEVITATING:
            return
        # Implausible probes.
        rng = self.sp.probe_range - self.sp.probe_res
        bad = not valid
        prev = self.prev_pos
        for k in range(5):
            p = pos[k]
            if abs(p) >= rng:
                bad = True
            if prev is not None:
                if abs(p - prev[k]) > 60e-6:
                    bad = True
                if p == prev[k]:
                    self.same_count[k] += 1
                    if self.same_count[k] >= 39:      # 40 identical readings
                        bad = True
                else:
                    self.same_count[k] = 0
        self.prev_pos = pos
        if bad:
            self.fault(C_IMPLAUSIBLE, True)
            return
        # Position error.
        t = self.t_sim() - self.t_state
        if st in (HOVER, TRACKING) or (st == LIFTOFF and t > 0.02):
            q = self.law.q
            worst = 0.0
            for k, w in ((0, 1.0), (1, 1.0), (2, 0.22), (3, 0.22)):
                e = abs(q[k] - self.ref_now[k][0]) * w
                worst = e if e > worst else worst
            if worst > 150e-6:
                self.fault(C_LIMIT, True)
                return
        # Coil current far from its reference for 20 ms.
        if st != LANDING and t > 0.02:
            off = False
            for k in range(8):
                ir = self.law.iref[k]
                if abs(cur[k] - ir) > max(1.0, 0.5 * ir):
                    off = True
                    break
            self.cur_bad = self.cur_bad + 1 if off else 0
            if self.cur_bad * self.T > 0.02:
                self.fault(C_IMPLAUSIBLE, True)

    def supervise_drive(self):
        """Drive faults, while levitating (in Idle a tripped drive is the host's to re-arm)."""
        df = self.drive_fault
        if df != 0 and self.state in LEVITATING:
            if df == 1 and self.bridge_enable != 0xFF:
                self.fault(C_DRIVE, False)
            elif df != 1:
                self.fault(C_DRIVE, True)

    def advance_state(self):
        """Time-driven transitions at the start of a cycle."""
        st = self.state
        t = self.t_sim() - self.t_state
        if st == LIFTOFF and t >= self.ramp:
            q = self.law.q
            if abs(q[0]) < 10e-6 and abs(q[1]) < 10e-6:
                self.goto(HOVER, C_LIFTOFF_DONE)
            elif t >= self.ramp + 0.5:
                self.fault(C_LIMIT, True)
        elif st == LANDING and t >= self.ramp:
            if self.fault_landing is not None:
                self.goto(FAULT, self.fault_landing)
            else:
                self.goto(IDLE, C_LANDING_DONE)

    # ---- frames -------------------------------------------------------------------------------

    def check(self, msg):
        """Format, length, CRC, counter. Returns (usable, counter step) or (False, 0)."""
        cid = msg.arbitration_id
        exp = self.expect.get(cid)
        if exp is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False, 0
        data = msg.data
        if bool(msg.is_fd) != exp[0] or len(data) != exp[1]:
            self.bad_format += 1
            return False, 0
        if e2e_crc(cid, data) != data[0]:
            self.bad_crc += 1
            return False, 0
        c = data[1]
        last = self.last_ctr.get(cid)
        self.last_ctr[cid] = c
        if last is None:
            return True, 1
        d = (c - last) & 0xFF
        if d == 0:
            self.repeated += 1
            self.last_ctr[cid] = last
            return False, 0
        if d > 1 and cid in self.sensor_ids:
            self.lost += d - 1
        return True, d

    def hb_frame(self):
        up = round_away(self.t_sim() * 1000.0) & 0xFFFFFFFF
        data = bytearray(self.m_hb.encode({"E2E_CRC": 0, "E2E_Counter": 0, "State": self.state,
                                           "Cause": self.cause, "Uptime": up},
                                          scaling=False, padding=True, strict=False))
        protect(ID_HB_CTL, data, self.hb_ctr)
        self.hb_ctr = (self.hb_ctr + 1) & 0xFF
        self.last_hb_wall = time.monotonic()
        return self.can.Message(arbitration_id=ID_HB_CTL, is_extended_id=False, data=data)

    def send_hb_alone(self):
        self.hb_pending = False
        self.bus.send_batch([self.hb_frame()])

    def duty_frames(self, duties, counter):
        out = []
        sc = self.duty_scale
        mx = self.duty_rawmax
        for m, names in zip(self.m_duty, self.duty_names):
            sig = {"E2E_CRC": 0, "E2E_Counter": 0}
            for n in names:
                k = int(n[4:]) - 1
                r = round_away(duties[k] * sc)
                sig[n] = mx if r > mx else (-mx if r < -mx else r)
            data = bytearray(m.encode(sig, scaling=False, padding=True, strict=False))
            protect(m.frame_id, data, counter)
            out.append(self.can.Message(arbitration_id=m.frame_id, is_extended_id=False,
                                        is_fd=self.fd, bitrate_switch=self.fd, data=data))
        return out

    def tel_frame(self, duties, compute_s):
        law = self.law
        q = law.q
        sig = {"E2E_CRC": 0, "E2E_Counter": 0,
               "EstY": q[0], "EstZ": q[1], "EstPsi": q[2], "EstTheta": q[3], "EstX": q[4],
               "RefY": self.ref_now[0][0], "RefZ": self.ref_now[1][0], "RefYAcc": self.ref_now[0][2],
               "ForceYF": law.force[0], "ForceZF": law.force[1], "ForceYR": law.force[2],
               "ForceZR": law.force[3], "ForceX": law.force[4],
               "CtlState": self.state, "ComputeTime": compute_s, "CutForceY": 0.0, "CutForceZ": 0.0}
        for k in range(8):
            sig["CurRef%d" % (k + 1)] = law.iref[k] if self.state in LEVITATING else 0.0
        raw = {}
        for n, v in sig.items():
            inv, lo, hi = self.tel_conv[n]
            r = round_away((lo if v < lo else (hi if v > hi else v)) * inv)
            raw[n] = r
        data = bytearray(self.m_tel.encode(raw, scaling=False, padding=True, strict=False))
        protect(ID_TEL_CTL, data, self.tel_ctr)
        self.tel_ctr = (self.tel_ctr + 1) & 0xFF
        return self.can.Message(arbitration_id=ID_TEL_CTL, is_extended_id=False, is_fd=True,
                                bitrate_switch=True, data=data)

    # ---- one control cycle ----------------------------------------------------------------------

    def compute_time(self, t_in):
        """TEL_CTL's ComputeTime: measured, or the fixed figure of --telemetry-compute-time-us
        (two lockstep runs then log the same frames)."""
        fixed = self.args.telemetry_compute_time_us
        return fixed * 1e-6 if fixed is not None else time.perf_counter() - t_in

    def cycle(self, t_in, counter, step, pos, valid, enc, cur):
        """A complete, new, valid sensor set: answer it with one duty set."""
        self.periods += step
        self.sets_complete += 1
        self.last_set_wall = t_in
        # The drive's report first (after a long gap it tells why the rotor dropped), then
        # the unusable periods since the last usable set (counter gap).
        self.supervise_drive()
        self.unusable_run += step - 1
        if self.unusable_run > 8 and self.state in LEVITATING:
            self.fault(C_E2E, False)
        self.unusable_run = 0
        self.advance_state()
        st = self.state
        if st in LEVITATING:
            self.ref_now = self.references()
            duties = self.law.step(pos, cur, self.udc, self.ref_now, step)
            self.supervise_set(pos, valid, cur)
            if self.state == FAULT:
                duties = self.law.idle()
        else:
            duties = self.law.idle()
            self.law.estimate(pos, step)
            self.ref_now = [(0.0, 0.0, 0.0)] * 5
        mis = self.args.misbehave
        if mis == "every-other" and self.sets_complete % 2 == 0:
            return
        echo = counter ^ 0x80 if mis == "wrong-counter" else counter
        # One batch per cycle. Default: the HB_CTL of a transition, the periodic HB_CTL,
        # TEL_CTL, then the duty set last (nothing of the cycle comes after the frame that
        # starts the plant's next period). --contract-order: docs/dut.md §3's order, the
        # transition's HB_CTL, the duty set, TEL_CTL, the periodic HB_CTL.
        frames = []
        if self.hb_pending:
            frames.append(self.hb_frame())
            self.hb_pending = False
            periodic = False
        else:
            periodic = (self.sets_answered + 1) % (400 if self.fd else 100) == 0
        if self.args.contract_order:
            frames += self.duty_frames(duties, echo)
            if self.args.telemetry:
                frames.append(self.tel_frame(duties, self.compute_time(t_in)))
            if periodic:
                frames.append(self.hb_frame())
        else:
            if periodic:
                frames.append(self.hb_frame())
            if self.args.telemetry:
                frames.append(self.tel_frame(duties, self.compute_time(t_in)))
            frames += self.duty_frames(duties, echo)
        self.bus.send_batch(frames)
        lat = time.perf_counter() - t_in
        self.lat.append(lat)
        if lat > self.T:
            self.lat_over += 1
        self.sets_answered += 1
        if self.args.die_after_sets is not None and self.sets_answered >= self.args.die_after_sets:
            log("--die-after-sets %d reached: exiting with status 1" % self.sets_answered)
            sys.stderr.flush()
            os._exit(1)

    def on_frame(self, msg, t_in):
        cid = msg.arbitration_id
        if cid not in self.expect:
            return
        ok, step = self.check(msg)
        is_trigger = cid == self.trigger
        if not ok:
            return
        data = msg.data
        m = self.msg[cid]
        if cid == ID_FD_SENS:
            s = m.decode(data, decode_choices=False)
            pos = (s["PosFrontY"], s["PosFrontZ"], s["PosRearY"], s["PosRearZ"], s["PosAxial"])
            cur = [s["CoilCur1"], s["CoilCur2"], s["CoilCur3"], s["CoilCur4"],
                   s["CoilCur5"], s["CoilCur6"], s["CoilCur7"], s["CoilCur8"]]
            self.bridge_enable = s["BridgeEnable"]
            self.drive_fault = s["DriveFault"]
            self.cycle(t_in, data[1], step, pos, s["SensValid"], s["EncCount"], cur)
        elif cid in self.sensor_ids:
            if cid == ID_CL_POS_A:
                self.cl_pos_a = m.decode(data, decode_choices=False)
            elif cid == ID_CL_POS_B:
                self.cl_pos_b = m.decode(data, decode_choices=False)
            elif cid == ID_CL_CUR_A:
                self.cl_cur_a = m.decode(data, decode_choices=False)
            if not is_trigger:
                self.cl_have[cid] = data[1]
                return
            # Complete: the three other frames arrived good since the previous trigger, with
            # the trigger's counter (all frames of a set carry the same one).
            have = self.cl_have
            self.cl_have = {}
            c = data[1]
            if len(have) != 3 or any(v != c for v in have.values()):
                # Incomplete set: unusable; its period counts.
                self.periods += step
                self.unusable_run += step
                if self.unusable_run > 8 and self.state in LEVITATING:
                    self.fault(C_E2E, False)
                return
            b = m.decode(data, decode_choices=False)
            pa, pb, ca = self.cl_pos_a, self.cl_pos_b, self.cl_cur_a
            pos = (pa["PosFrontY"], pa["PosFrontZ"], pa["PosRearY"], pb["PosRearZ"], pb["PosAxial"])
            cur = [ca["CoilCur1"], ca["CoilCur2"], ca["CoilCur3"], ca["CoilCur4"],
                   b["CoilCur5"], b["CoilCur6"], b["CoilCur7"], b["CoilCur8"]]
            self.cycle(t_in, data[1], step, pos, pb["SensValid"], pb["EncCount"], cur)
        elif cid == ID_DRV_STATUS:
            s = m.decode(data, decode_choices=False)
            u = s["DcLinkVoltage"]
            if u > 1.0:
                self.udc = u
            if not self.fd:
                self.bridge_enable = s["BridgeEnable"]
                self.drive_fault = s["DriveFault"]
        elif cid == ID_HB_PLANT:
            s = m.decode(data, decode_choices=False)
            st = s["State"]
            if st == 1:
                self.send_hb_alone()
            elif st == 4:
                if not self.stopping:
                    log("plant stopping")
                self.stopping = True
        elif cid == ID_HOST_MODE:
            s = m.decode(data, decode_choices=False)
            cmd = s["Command"]
            if 0 <= cmd <= 6:
                log("HOST_MODE", cmd, "in", STATE_NAMES[self.state])
                self.host_mode(cmd, s)
        # HOST_SPEED, HOST_TRAJ, HOST_COMP, HOST_CUT, HB_HOST: checked, not used.

    # ---- main loop ------------------------------------------------------------------------------

    def run(self):
        can = self.can
        try:
            # python-can finds the interface "amb" by its entry point (python/pyproject.toml).
            self.bus = can.Bus(interface="amb", channel=self.args.bus, spin_us=self.args.spin_us)
        except can.exceptions.CanInterfaceNotImplementedError:
            # Not installed: the package next to this repository's examples.
            sys.path.insert(0, os.path.normpath(os.path.join(HERE, "..", "..", "python")))
            from amb_hil_can import AmbBus
            self.bus = AmbBus(channel=self.args.bus, spin_us=self.args.spin_us)
        log("joined %s, profile %s, period %.0f us, sensor timeout %.1f s"
            % (self.args.bus, self.profile, self.T * 1e6, self.sensor_timeout))
        self.hb_pending = False
        self.bus.send_batch([self.hb_frame()])   # at start: Idle, Startup
        term = {"flag": False}

        def on_signal(signum, frame):
            term["flag"] = True

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        recv = self.bus.recv
        pc = time.perf_counter
        mono = time.monotonic
        try:
            while not term["flag"] and not self.exit_now:
                msg = recv(0.01)
                if msg is not None:
                    self.on_frame(msg, pc())
                    if msg.arbitration_id != self.trigger:
                        continue
                now = mono()
                if self.hb_pending and now - self.hb_pending_wall > 0.1:
                    self.send_hb_alone()
                elif now - self.last_hb_wall > 0.1 and (
                        self.last_set_wall is None or pc() - self.last_set_wall > 0.1):
                    self.send_hb_alone()
                if (self.last_set_wall is not None and not self.stopping
                        and pc() - self.last_set_wall > self.sensor_timeout):
                    self.sensor_timeouts += 1
                    self.last_set_wall = pc()
                    log("sensor timeout")
                    if self.state in LEVITATING:
                        self.goto(FAULT, C_SENSOR_TIMEOUT)
                        self.send_hb_alone()
        finally:
            try:
                self.hb_pending = False
                self.bus.send_batch([self.hb_frame()])
            except Exception as e:  # the bus may be gone at the end
                log("last HB_CTL not sent:", e)
            self.write_report()
            log("exit: %d sets answered, bad_crc %d, repeated %d, lost %d, bad format %d"
                % (self.sets_answered, self.bad_crc, self.repeated, self.lost, self.bad_format))
            try:
                self.bus.shutdown()
            except Exception:
                pass

    def write_report(self):
        if not self.args.out:
            return
        rep = {"bad_crc": self.bad_crc, "repeated": self.repeated, "lost": self.lost,
               "sensor_timeouts": self.sensor_timeouts}
        if len(self.lat):
            s = sorted(self.lat)
            rep["latency_p99_s"] = s[min(len(s) - 1, int(math.ceil(0.99 * len(s))) - 1)]
            rep["latency_max_s"] = s[-1]
            rep["latency_over_period"] = self.lat_over
        rep["sets_answered"] = self.sets_answered
        rep["final_state"] = self.state
        os.makedirs(self.args.out, exist_ok=True)
        path = os.path.join(self.args.out, "controller.json")
        with open(path + ".tmp", "w") as f:
            json.dump(rep, f, indent=1)
        os.replace(path + ".tmp", path)


# --------------------------------------------------------------------------------------------
# Self-test against the worked examples of docs/dut.md §2

def self_test(args):
    import cantools
    db = cantools.database.load_file(args.dbc)
    assert crc8(b"123456789") ^ 0xFF == 0x4B
    m = {x.name: x for x in db.messages}
    d = bytearray(m["HB_CTL"].encode({"E2E_CRC": 0, "E2E_Counter": 0, "State": 1, "Cause": 9,
                                      "Uptime": 0}, scaling=False, padding=True, strict=False))
    protect(ID_HB_CTL, d, 0)
    assert d.hex() == "f400010900000000", d.hex()
    sens = bytes.fromhex("01050A00ECFF1E00D8FF3200E1901C11380938091C1138093809E80318FCFF00")
    assert e2e_crc(ID_FD_SENS, sens) == sens[0]
    s = m["FD_SENS"].decode(sens, decode_choices=False)
    assert s["EncCount"] == 4321 and abs(s["CoilCur1"] - 2.19) < 1e-9
    sig = {"E2E_CRC": 0, "E2E_Counter": 0}
    for k, v in enumerate((0.1, -0.2, 0.5, -1, 0, 0.25, -0.25, 1)):
        sig["Duty%d" % (k + 1)] = round_away(v / 5e-5)
    d = protect(ID_FD_DUTY, bytearray(m["FD_DUTY"].encode(sig, scaling=False)), 5)
    assert d.hex() == "8205d00760f01027e0b10000881378ec204e0000", d.hex()
    z = {"E2E_CRC": 0, "E2E_Counter": 0, **{"Duty%d" % k: 0 for k in range(1, 9)}}
    assert protect(ID_FD_DUTY, bytearray(m["FD_DUTY"].encode(z, scaling=False)), 5).hex() == "c505" + "00" * 18
    sig = {"E2E_CRC": 0, "E2E_Counter": 0}
    for k, v in enumerate((0.1, -0.2, 0.5, -1)):
        sig["Duty%d" % (k + 1)] = round_away(v / 5e-4)
    d = protect(ID_CL_DUTY_A, bytearray(m["CL_DUTY_A"].encode(sig, scaling=False)), 0x2A)
    assert d.hex() == "822ac800e7e80383", d.hex()
    za = {"E2E_CRC": 0, "E2E_Counter": 0, **{"Duty%d" % k: 0 for k in range(1, 5)}}
    zb = {"E2E_CRC": 0, "E2E_Counter": 0, **{"Duty%d" % k: 0 for k in range(5, 9)}}
    assert protect(ID_CL_DUTY_A, bytearray(m["CL_DUTY_A"].encode(za, scaling=False)), 5).hex() == "1d05000000000000"
    assert protect(ID_CL_DUTY_B, bytearray(m["CL_DUTY_B"].encode(zb, scaling=False)), 5).hex() == "7805000000000000"
    lev = bytes.fromhex("C500010000000000")
    assert e2e_crc(ID_HOST_MODE, lev) == lev[0]
    # Hover currents of docs/dut.md §1 from the allocation and the inverse force law.
    sp = Spindle(args.spindle)
    law = Law(sp, 250e-6, "fd")
    hover = [2.1886, 1.1785, 1.1785, 2.1886, 1.1785, 1.1785, 1.1785, 1.1785]
    law.step((0.0,) * 5, hover, 48.0, [(0.0, 0.0, 0.0)] * 5)
    i = law.iref
    assert abs(i[0] - 2.19) < 0.005 and abs(i[1] - 1.18) < 0.005 and abs(i[3] - 2.19) < 0.005, i
    print("self-test: worked examples 1-3, the first Levitate and the hover currents agree")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bus", help="bench bus string, e.g. local:NAME")
    p.add_argument("--profile", choices=["fd", "classic"], default="fd")
    p.add_argument("--out", help="directory for controller.json")
    p.add_argument("--dbc", default=DEFAULT_DBC)
    p.add_argument("--spindle", default=DEFAULT_SPINDLE, help="nominal spindle file")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="the run's clock ({clock}); sets the default sensor timeout")
    p.add_argument("--sensor-timeout-ms", type=float, default=None,
                   help="sensor watchdog, wall ms (default 60000 lockstep, 200 realtime)")
    p.add_argument("--telemetry-compute-time-us", type=float, default=None,
                   help="report this compute time in TEL_CTL instead of the measured one")
    p.add_argument("--misbehave", choices=["none", "every-other", "wrong-counter"], default="none")
    p.add_argument("--die-after-sets", type=int, default=None)
    p.add_argument("--no-telemetry", dest="telemetry", action="store_false",
                   help="do not send TEL_CTL")
    p.add_argument("--contract-order", action="store_true",
                   help="send a cycle's frames in docs/dut.md §3's order (duty set before "
                        "TEL_CTL and the periodic HB_CTL) instead of the duty set last")
    p.add_argument("--spin-us", type=int, default=200, help="amb bus receive spin, us")
    p.add_argument("--self-test", action="store_true", help="check the worked examples and exit")
    args = p.parse_args(argv)
    if args.self_test:
        self_test(args)
        return 0
    if not args.bus:
        p.error("--bus is required")
    Controller(args).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
