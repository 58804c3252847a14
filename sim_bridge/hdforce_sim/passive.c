/* Passive forces of the simulated joint modules, evaluated by MuJoCo at every integrator stage.
 *
 * This is the simulator's own drive model (the plant); it shares no code with the controllers.
 * Per module i (link side angle q_i = sum_j T[i][j] r_j, rotor / wave-generator angle th_i):
 *   ke_i    = sum_k a_k sin(o_k th_i + p_k)                 kinematic error (rad, link side)
 *   delta_i = th_i / N_i + ke_i - q_i                       deflection (rad, link side)
 *   tau_s   = spring(delta_i)                               paper: eqs. 9-13 inverted by Newton,
 *                                                           linear beyond tau_lim; catalog:
 *                                                           piecewise linear K1, K2, K3
 *   tau_i   = tau_s + z_i + c_t ddelta_i                    z: Dahl hysteresis state (an
 *                                                           actuator activation, integrated by
 *                                                           the RK4 integrator), c_t: damping
 *   rotor:  -tau_i / N - tau_i dke/dth - b_m w - c_m tanh(w/S) - (c_d + mu |tau_i| / N) tanh(w/S)
 *           - brake                                         (motor side, S = N s)
 *   link:   Q_q_i = tau_i - b_l v_i - c_l tanh(v_i / s)   (module coordinates)
 *           Q_r = T^T Q_q                                  (virtual work)
 *   act_dyn: dz/dt = sigma_h (ddelta - |ddelta| z / tau_h)
 *          = r (tau_h sign(ddelta) - z),  r = sigma_h |ddelta| / tau_h, capped at
 *            hys_rate_max = 1 / physics_dt: a fast stroke (a braked rotor) makes r huge and
 *            the equation stiff beyond RK4's stability; capped, z still relaxes to +-tau_h
 *            within a step or two, and |z| <= tau_h holds.
 *
 * hdforce_sim.passive holds a pure-Python mirror (the fallback); tests check that the two agree
 * to 1e-12.
 *
 * mjcb_passive and mjcb_act_dyn are process-global: parameters are registered per mjModel
 * pointer, and the callbacks do nothing for a model that is not registered.
 */
#include <math.h>
#include <stddef.h>

#include <mujoco/mujoco.h>

#define HDF_MAXN 16
#define HDF_MAXH 4
#define HDF_MAXMODELS 64

typedef struct {
  int n;
  int rotor_qadr[HDF_MAXN];
  int rotor_dadr[HDF_MAXN];
  int link_qadr[HDF_MAXN];
  int link_dadr[HDF_MAXN];
  double T[HDF_MAXN * HDF_MAXN]; /* row major, q = T r */
  double N[HDF_MAXN];
  double K_fo[HDF_MAXN];
  double C_f[HDF_MAXN];
  double K_go[HDF_MAXN];
  double C_g[HDF_MAXN];
  double tau_lim[HDF_MAXN]; /* tau_model_limit */
  double d_lim[HDF_MAXN];   /* deflection(tau_lim) */
  double k_end[HDF_MAXN];   /* stiffness(tau_lim) */
  double link_viscous[HDF_MAXN];
  double link_coulomb[HDF_MAXN];
  double motor_viscous[HDF_MAXN];
  double motor_coulomb[HDF_MAXN];
  double vscale[HDF_MAXN];
  double mvscale[HDF_MAXN]; /* motor side: N times the link-side scale */
  int brake_on[HDF_MAXN];
  double brake_angle[HDF_MAXN];
  double brake_k[HDF_MAXN];
  double brake_c[HDF_MAXN];
  /* plant-only drive effects */
  int spring_type[HDF_MAXN]; /* 0 paper, 1 catalog */
  double cat_K1[HDF_MAXN];
  double cat_K2[HDF_MAXN];
  double cat_K3[HDF_MAXN];
  double cat_T1[HDF_MAXN];
  double cat_T2[HDF_MAXN];
  int ke_n[HDF_MAXN];
  double ke_order[HDF_MAXN * HDF_MAXH];
  double ke_amp[HDF_MAXN * HDF_MAXH];
  double ke_phase[HDF_MAXN * HDF_MAXH];
  double damping[HDF_MAXN];
  double drive_coulomb[HDF_MAXN];
  double drive_load[HDF_MAXN];
  int hys_act[HDF_MAXN]; /* actuator id of the hysteresis state, -1 for none */
  int hys_adr[HDF_MAXN]; /* its address in act */
  double hys_tau[HDF_MAXN];
  double hys_sigma[HDF_MAXN];
  double hys_rate_max; /* largest relaxation rate of z (1/s): 1 / physics_dt */
} hdf_params;

static const mjModel* reg_model[HDF_MAXMODELS];
static const hdf_params* reg_params[HDF_MAXMODELS];

static double deflection(const hdf_params* p, int i, double tau) {
  double n = p->N[i], cf = p->C_f[i], cg = p->C_g[i];
  double tg = tau / n;
  double wg = copysign(1.0 - exp(-cg * fabs(tg)), tg) / (cg * p->K_go[i]);
  return atan(cf * tau) / (cf * p->K_fo[i]) + wg / n;
}

static double compliance(const hdf_params* p, int i, double tau) {
  double n = p->N[i], cf = p->C_f[i];
  return 1.0 / (p->K_fo[i] * (1.0 + (cf * tau) * (cf * tau)))
         + exp(-p->C_g[i] * fabs(tau) / n) / (p->K_go[i] * n * n);
}

/* Compliance.torque_from_deflection with tol = 1e-14; |delta| < max_deflection assumed. */
static double torque_from_deflection(const hdf_params* p, int i, double delta) {
  double s = delta >= 0.0 ? 1.0 : -1.0;
  double target = fabs(delta);
  double n = p->N[i];
  double wg_max = 1.0 / (p->C_g[i] * p->K_go[i] * n);
  double arg = p->C_f[i] * p->K_fo[i] * (target - wg_max);
  double tau = arg > 0.0 ? tan(arg) / p->C_f[i] : 0.0;
  for (int k = 0; k < 100; k++) {
    double err = deflection(p, i, tau) - target;
    if (fabs(err) <= 1e-14) break;
    double step = err / compliance(p, i, tau);
    tau -= step;
    if (fabs(step) <= 1e-15 * fmax(1.0, fabs(tau))) break;
  }
  return s * tau;
}

static double catalog_torque(const hdf_params* p, int i, double delta) {
  double a = fabs(delta);
  double d1 = p->cat_T1[i] / p->cat_K1[i];
  double d2 = d1 + (p->cat_T2[i] - p->cat_T1[i]) / p->cat_K2[i];
  double t;
  if (a <= d1) t = p->cat_K1[i] * a;
  else if (a <= d2) t = p->cat_T1[i] + p->cat_K2[i] * (a - d1);
  else t = p->cat_T2[i] + p->cat_K3[i] * (a - d2);
  return copysign(t, delta);
}

/* The spring torque at deflection delta (N m, link side). */
double hdf_simulator_torque(const hdf_params* p, int i, double delta) {
  if (p->spring_type[i] == 1) return catalog_torque(p, i, delta);
  if (fabs(delta) <= p->d_lim[i]) return torque_from_deflection(p, i, delta);
  return copysign(p->tau_lim[i] + p->k_end[i] * (fabs(delta) - p->d_lim[i]), delta);
}

/* Kinematic error (rad) and its derivative in th at the wave-generator angle th. */
static void kinematic_error(const hdf_params* p, int i, double th, double* ke, double* dke) {
  double e = 0.0, de = 0.0;
  for (int k = 0; k < p->ke_n[i]; k++) {
    double o = p->ke_order[i * HDF_MAXH + k], a = p->ke_amp[i * HDF_MAXH + k];
    double arg = o * th + p->ke_phase[i * HDF_MAXH + k];
    e += a * sin(arg);
    de += a * o * cos(arg);
  }
  *ke = e;
  *dke = de;
}

/* Module i's deflection and its rate at (qpos, qvel). */
static void deflection_state(const hdf_params* p, int i, const double* qpos, const double* qvel,
                             double* delta, double* ddelta, double* ke_out,
                             double* dke_out) {
  double q = 0.0, v = 0.0;
  for (int j = 0; j < p->n; j++) {
    q += p->T[i * HDF_MAXN + j] * qpos[p->link_qadr[j]];
    v += p->T[i * HDF_MAXN + j] * qvel[p->link_dadr[j]];
  }
  double th = qpos[p->rotor_qadr[i]], w = qvel[p->rotor_dadr[i]];
  double ke, dke;
  kinematic_error(p, i, th, &ke, &dke);
  *delta = th / p->N[i] + ke - q;
  *ddelta = w * (1.0 / p->N[i] + dke) - v;
  *ke_out = ke;
  *dke_out = dke;
}

/* Adds the modules' passive forces at (qpos, qvel, act) to qfrc; parts (5 n, when not NULL)
 * gets, per module, [tau, spring torque, hysteresis torque, damping torque, kinematic error]. */
void hdf_eval(const hdf_params* p, const double* qpos, const double* qvel, const double* act,
              double* qfrc, double* parts) {
  int n = p->n;
  double Qq[HDF_MAXN];
  for (int i = 0; i < n; i++) {
    double q = 0.0, v = 0.0;
    for (int j = 0; j < n; j++) {
      q += p->T[i * HDF_MAXN + j] * qpos[p->link_qadr[j]];
      v += p->T[i * HDF_MAXN + j] * qvel[p->link_dadr[j]];
    }
    double th = qpos[p->rotor_qadr[i]], w = qvel[p->rotor_dadr[i]];
    double delta, ddelta, ke, dke;
    deflection_state(p, i, qpos, qvel, &delta, &ddelta, &ke, &dke);
    double tau_s = hdf_simulator_torque(p, i, delta);
    double z = (p->hys_adr[i] >= 0 && act) ? act[p->hys_adr[i]] : 0.0;
    double tau_d = p->damping[i] * ddelta;
    double tau = tau_s + z + tau_d;
    if (parts) {
      parts[5 * i] = tau;
      parts[5 * i + 1] = tau_s;
      parts[5 * i + 2] = z;
      parts[5 * i + 3] = tau_d;
      parts[5 * i + 4] = ke;
    }
    double s = p->vscale[i];
    double sm = tanh(w / p->mvscale[i]);
    double fr = -tau / p->N[i] - tau * dke - p->motor_viscous[i] * w
                - p->motor_coulomb[i] * sm
                - (p->drive_coulomb[i] + p->drive_load[i] * fabs(tau) / p->N[i]) * sm;
    if (p->brake_on[i]) fr -= p->brake_k[i] * (th - p->brake_angle[i]) + p->brake_c[i] * w;
    qfrc[p->rotor_dadr[i]] += fr;
    Qq[i] = tau - p->link_viscous[i] * v - p->link_coulomb[i] * tanh(v / s);
  }
  for (int j = 0; j < n; j++) {
    double Qr = 0.0;
    for (int i = 0; i < n; i++) Qr += p->T[i * HDF_MAXN + j] * Qq[i];
    qfrc[p->link_dadr[j]] += Qr;
  }
}

static const hdf_params* lookup(const mjModel* m) {
  for (int k = 0; k < HDF_MAXMODELS; k++) {
    if (reg_model[k] == m) return reg_params[k];
  }
  return NULL;
}

/* The mjcb_passive callback. */
void hdf_passive(const mjModel* m, mjData* d) {
  const hdf_params* p = lookup(m);
  if (p) hdf_eval(p, d->qpos, d->qvel, d->act, d->qfrc_passive, NULL);
}

/* dz/dt of module i's hysteresis state at (qpos, qvel, act). */
double hdf_hysteresis_rate(const hdf_params* p, int i, const double* qpos, const double* qvel,
                           const double* act) {
  double delta, ddelta, ke, dke;
  deflection_state(p, i, qpos, qvel, &delta, &ddelta, &ke, &dke);
  double z = act[p->hys_adr[i]];
  double r = p->hys_sigma[i] * fabs(ddelta) / p->hys_tau[i];
  if (r <= p->hys_rate_max) return p->hys_sigma[i] * (ddelta - fabs(ddelta) * z / p->hys_tau[i]);
  return p->hys_rate_max * (copysign(p->hys_tau[i], ddelta) - z);
}

/* The mjcb_act_dyn callback: only the hysteresis actuators have user dynamics. */
mjtNum hdf_act_dyn(const mjModel* m, const mjData* d, int id) {
  const hdf_params* p = lookup(m);
  if (!p) return 0.0;
  for (int i = 0; i < p->n; i++) {
    if (p->hys_act[i] == id) return hdf_hysteresis_rate(p, i, d->qpos, d->qvel, d->act);
  }
  return 0.0;
}

/* Returns 0 on success, -1 when the registry is full or the parameters are invalid. */
int hdf_register(const mjModel* m, const hdf_params* p) {
  if (!m || !p || p->n < 1 || p->n > HDF_MAXN) return -1;
  for (int k = 0; k < HDF_MAXMODELS; k++) {
    if (reg_model[k] == m) {
      reg_params[k] = p;
      return 0;
    }
  }
  for (int k = 0; k < HDF_MAXMODELS; k++) {
    if (reg_model[k] == NULL) {
      reg_params[k] = p;
      reg_model[k] = m;
      return 0;
    }
  }
  return -1;
}

void hdf_unregister(const mjModel* m) {
  for (int k = 0; k < HDF_MAXMODELS; k++) {
    if (reg_model[k] == m) {
      reg_model[k] = NULL;
      reg_params[k] = NULL;
    }
  }
}

int hdf_maxn(void) { return HDF_MAXN; }

int hdf_maxh(void) { return HDF_MAXH; }
