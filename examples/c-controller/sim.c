/*
 * Offline check of controller.c's control law against a small model of the bench's plant
 * (rigid rotor, the force law F = mu i^2/g^2 of spindle/src/geometry.rs, coils
 * d(lambda)/dt = u - R i with lambda = 2 mu i / g, backup bearings, probe noise, the
 * contract's delay from sample to effect). Not the bench: a tuning aid before the VM.
 *
 *   gcc -O2 -Wall -Wextra -Wno-unused-function -o sim sim.c -lm && ./sim [fd|classic] [land]
 *
 * Environment (all optional):
 *   SIM_MU=f          the true magnet constant is f times the nominal one
 *   SIM_DELAY_US=d    sample-to-effect delay of a duty set (default: the contract's worst case)
 *   SIM_LOAD=F        hover_load_step: F on the tool (x = 0.30 m) along z and F/2 along y from
 *                     0.6 s for SIM_LOAD_S (0.2) s; prints the peak centre displacement in
 *                     0.6-0.9 s (the scenario's limit 42.2 um) and the rms in 0.9-1.2 s
 *   SIM_STUCK=k       probe k (0 front y .. 4 axial) holds its reading from 0.6 s
 *   SIM_SENS_HZ=f     a 2 um sine of f Hz added to probe SIM_SENS_PROBE (0) from 0.5 s: prints
 *                     |G_s| = |(reading with excitation) / excitation| (ISO 14839-3)
 *   SIM_DUR=s         simulated time (default 1.0 s, 1.6 s with land, 1.4 s with a fault)
 */
#define AMB_CTL_NO_MAIN
#include "controller.c"

static double gauss(void)
{
    static uint64_t s = 0x9E3779B97F4A7C15ull;
    double u[2];
    for (int k = 0; k < 2; k++) {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        u[k] = ((double)(s >> 11) + 0.5) / 9007199254740992.0;
    }
    return sqrt(-2.0 * log(u[0])) * cos(2.0 * M_PI * u[1]);
}

int main(int argc, char **argv)
{
    int fd = !(argc > 1 && !strcmp(argv[1], "classic"));
    int land = argc > 2 && !strcmp(argv[2], "land");
    double T = fd ? 250e-6 : 1e-3;
    double delay = fd ? 205.6e-6 : 830e-6; /* docs/dut.md §3, worst case */
    double dur = land ? 1.6 : 1.0;
    struct ctl c;
    ctl_init(&c, T);
    crc_init();

    /* plant state */
    double q[5] = {-0.25e-3 - 0.25e-6, 0, 0, 0, 0}, v[5] = {0}; /* y z th ps x */
    double lam[8] = {0}, duty_now[8] = {0}, duty_q[8][8] = {{0}}, t_q[8];
    int q_head = 0, q_tail = 0;
    const double kc = 2e8, dc = 2e4, cl = 0.25e-3;
    const double runout[4] = {1.458e-6, -1.0e-6, 1.641e-6, 0.964e-6};
    const double xs[2] = {X_BEARING_F, X_BEARING_R};
    int sub = 100;
    double dt = T / sub;
    long steps;
    int contact_prev = 1, touchdowns = 0;
    double last_end = -1;
    const double muf = getenv("SIM_MU") ? atof(getenv("SIM_MU")) : 1.0;
    if (getenv("SIM_DELAY_US"))
        delay = atof(getenv("SIM_DELAY_US")) * 1e-6;
    const double load = getenv("SIM_LOAD") ? atof(getenv("SIM_LOAD")) : 0.0;
    const double load_s = getenv("SIM_LOAD_S") ? atof(getenv("SIM_LOAD_S")) : 0.2;
    const int stuck = getenv("SIM_STUCK") ? atoi(getenv("SIM_STUCK")) : -1;
    const double sens_hz = getenv("SIM_SENS_HZ") ? atof(getenv("SIM_SENS_HZ")) : 0.0;
    const int sens_probe = getenv("SIM_SENS_PROBE") ? atoi(getenv("SIM_SENS_PROBE")) : 0;
    if (load > 0 || stuck >= 0)
        dur = 1.4;
    if (getenv("SIM_DUR"))
        dur = atof(getenv("SIM_DUR"));
    steps = lround(dur / dt);
    double stuck_val = 0, sens_c = 0, sens_s = 0, load_peak = 0, load_sum2 = 0;
    long load_n = 0, sens_n = 0;
    double sum2 = 0, peak = 0, imax = 0, dmax = 0;
    long nwin = 0;
    int st_prev = c.state;
    uint8_t cnt = 0;
    for (long n = 0; n < steps; n++) {
        double t = n * dt;
        double i[8], g[8];
        /* gaps and currents */
        for (int b = 0; b < 2; b++) {
            double r = xs[b] - q[4];
            double yb = q[0] + r * q[2], zb = q[1] - r * q[3];
            for (int k = 0; k < 3; k++)
                g[3 * b + k] = AIR_GAP - (NY[k] * yb + NZ[k] * zb);
        }
        g[6] = AIR_GAP - q[4];
        g[7] = AIR_GAP + q[4];
        for (int k = 0; k < 8; k++)
            i[k] = lam[k] * g[k] / (2 * muf * MU_MAG);
        if (n % sub == 0) {
            /* sample */
            struct sensor_set s;
            memset(&s, 0, sizeof s);
            s.counter = cnt++;
            const double xp[2] = {X_SENSOR_F, X_SENSOR_R};
            for (int b = 0; b < 2; b++) {
                double r = xp[b] - q[4];
                double yp = q[0] + r * q[2], zp = q[1] - r * q[3];
                s.pos[2 * b] = 1e-7 * lround((yp + runout[2 * b] + 0.2e-6 * gauss()) / 1e-7);
                s.pos[2 * b + 1] = 1e-7 * lround((zp + runout[2 * b + 1] + 0.2e-6 * gauss()) / 1e-7);
            }
            s.pos[4] = 1e-7 * lround((q[4] + 0.2e-6 * gauss()) / 1e-7);
            if (stuck >= 0 && t >= 0.6) {
                if (fabs(t - 0.6) < T / 2)
                    stuck_val = s.pos[stuck];
                s.pos[stuck] = stuck_val;
            }
            if (sens_hz > 0 && t >= 0.5) {
                /* Excitation added to the reading; G_s over whole cycles after 0.2 s of settling. */
                double w = 2 * M_PI * sens_hz * (t - 0.5), ex = 2e-6 * sin(w);
                s.pos[sens_probe] += ex;
                double cycles = floor((dur - 0.7) * sens_hz);
                if (t >= 0.7 && t < 0.7 + cycles / sens_hz) {
                    sens_c += s.pos[sens_probe] * cos(w);
                    sens_s += s.pos[sens_probe] * sin(w);
                    sens_n++;
                }
            }
            double lsb = fd ? 5e-4 : 4e-3;
            for (int k = 0; k < 8; k++)
                s.cur[k] = lsb * lround((i[k] + 2e-3 * gauss()) / lsb);
            s.valid = 1;
            s.bridges = 0xFF;
            if (fabs(t - 0.02) < T / 2)
                ctl_command(&c, CMD_LEVITATE);
            if (land && fabs(t - 1.0) < T / 2)
                ctl_command(&c, CMD_LAND);
            ctl_cycle(&c, &s);
            if (c.state != st_prev) {
                printf("t=%.4f state %d cause %d\n", t, c.state, c.cause);
                st_prev = c.state;
            }
            memcpy(duty_q[q_tail & 7], c.duty, sizeof c.duty);
            t_q[q_tail++ & 7] = t + delay;
            for (int k = 0; k < 8; k++) {
                if (fabs(c.duty[k]) > dmax)
                    dmax = fabs(c.duty[k]);
            }
        }
        while (q_head != q_tail && t >= t_q[q_head & 7]) {
            memcpy(duty_now, duty_q[q_head & 7], sizeof duty_now);
            q_head++;
        }
        /* forces */
        double Fy = -ROTOR_MASS * GRAVITY, Fz = 0, Mth = 0, Mps = 0, Fx = 0;
        if (load > 0 && t >= 0.6 && t < 0.6 + load_s) {
            /* The plant's cut impulse: F along z, radial ratio 0.5 along y, at the tool. */
            const double rt = 0.30 - q[4];
            Fy += 0.5 * load;
            Fz += load;
            Mth += rt * 0.5 * load;
            Mps -= rt * load;
        }
        for (int b = 0; b < 2; b++) {
            double r = xs[b] - q[4];
            for (int k = 0; k < 3; k++) {
                int m = 3 * b + k;
                double f = muf * MU_MAG * i[m] * i[m] / (g[m] * g[m]);
                Fy += f * NY[k];
                Fz += f * NZ[k];
                Mth += r * f * NY[k];
                Mps -= r * f * NZ[k];
            }
        }
        Fx += muf * MU_MAG * i[6] * i[6] / (g[6] * g[6]) - muf * MU_MAG * i[7] * i[7] / (g[7] * g[7]);
        /* backup bearings at +-0.25 m */
        int contact = 0;
        for (int b = 0; b < 2; b++) {
            double a = b ? -0.25 : 0.25;
            double r = a - q[4];
            double ya = q[0] + r * q[2], za = q[1] - r * q[3];
            double vy = v[0] + r * v[2], vz = v[1] - r * v[3];
            double rr = hypot(ya, za);
            if (rr > cl) {
                contact = 1;
                double uy = ya / rr, uz = za / rr;
                double fn = kc * (rr - cl) + dc * (vy * uy + vz * uz);
                if (fn < 0)
                    fn = 0;
                Fy -= fn * uy;
                Fz -= fn * uz;
                Mth -= r * fn * uy;
                Mps += r * fn * uz;
            }
        }
        if (fabs(q[4]) > cl)
            Fx -= kc * (fabs(q[4]) - cl) * (q[4] > 0 ? 1 : -1) + dc * v[4];
        /* The plant's rule (plant-emulator/src/plant.rs): an onset after 50 ms of free flight. */
        if (!contact && contact_prev)
            last_end = t;
        if (contact && !contact_prev && (last_end < 0 || t - last_end >= 0.05)) {
            touchdowns++;
            printf("touchdown at t=%.4f\n", t);
        }
        contact_prev = contact;
        double acc[5] = {Fy / ROTOR_MASS, Fz / ROTOR_MASS, Mth / ROTOR_J2, Mps / ROTOR_J2, Fx / ROTOR_MASS};
        for (int j = 0; j < 5; j++) {
            v[j] += acc[j] * dt;
            q[j] += v[j] * dt;
        }
        for (int k = 0; k < 8; k++) {
            lam[k] += (duty_now[k] * c.udc - R_COIL * i[k]) * dt;
            if (fabs(i[k]) > imax)
                imax = fabs(i[k]);
        }
        if (t >= 0.6 && t <= 0.9) {
            double p = fmax(fabs(q[0]), fabs(q[1]));
            if (p > load_peak)
                load_peak = p;
        } else if (t > 0.9 && t <= 1.2) {
            load_sum2 += q[0] * q[0] + q[1] * q[1];
            load_n++;
        }
        if (t >= 0.5 && t <= 1.0) {
            sum2 += q[0] * q[0] + q[1] * q[1];
            nwin++;
            double p = fmax(fabs(q[0]), fabs(q[1]));
            if (p > peak)
                peak = p;
        }
        if (n % (sub * (fd ? 400 : 100)) == 0)
            printf("t=%.3f y=%8.2f z=%7.2f th=%8.2f ps=%7.2f x=%7.2f um  i1=%.3f i2=%.3f i7=%.3f st=%d\n",
                   t, q[0] * 1e6, q[1] * 1e6, q[2] * 1e6, q[3] * 1e6, q[4] * 1e6, i[0], i[1], i[6], c.state);
    }
    double rms = sqrt(sum2 / (double)nwin);
    printf("%s: final state %d, hover rms %.3f um (<5), peak %.3f um (<10), touchdowns %d, "
           "max |i| %.3f A, max |duty| %.3f\n",
           fd ? "fd" : "classic", c.state, rms * 1e6, peak * 1e6, touchdowns, imax, dmax);
    if (load > 0)
        printf("load %.0f N: peak %.2f um in 0.6-0.9 s (<= 42.2), rms %.3f um in 0.9-1.2 s (<= 5)\n",
               load, load_peak * 1e6, sqrt(load_sum2 / (double)(load_n ? load_n : 1)) * 1e6);
    if (sens_hz > 0 && sens_n)
        printf("sensitivity probe %d at %.1f Hz: |G_s| = %.3f\n", sens_probe, sens_hz,
               2.0 * hypot(sens_c, sens_s) / (double)sens_n / 2e-6);
    return 0;
}
