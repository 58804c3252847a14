/* Passive forces of the hdforce joint modules, evaluated by MuJoCo at every integrator stage.
 *
 * Per module i (link side angle q_i = sum_j T[i][j] r_j, rotor angle theta_m_i):
 *   delta_i = theta_m_i / N_i - q_i                     deflection (rad, link side)
 *   tau_i   = simulator_torque(delta_i)                 eqs. 9-13, inverse by Newton, linear
 *                                                       continuation beyond tau_model_limit
 *   rotor:  -tau_i / N_i - b_m w - c_m tanh(w / s) - brake        (motor side)
 *   link:   Q_q_i = tau_i - b_l v_i - c_l tanh(v_i / s)          (module coordinates)
 *           Q_r = T^T Q_q                                         (virtual work)
 *
 * This file mirrors hdforce.harmonic_drive.Compliance and hdforce_sim.passive (the Python
 * fallback) line by line; tests check that the two agree to 1e-12.
 *
 * mjcb_passive is process-global: parameters are registered per mjModel pointer, and the
 * callback does nothing for a model that is not registered.
 */
#include <math.h>
#include <stddef.h>

#include <mujoco/mujoco.h>

#define HDF_MAXN 16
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

/* Compliance.simulator_torque */
double hdf_simulator_torque(const hdf_params* p, int i, double delta) {
  if (fabs(delta) <= p->d_lim[i]) return torque_from_deflection(p, i, delta);
  return copysign(p->tau_lim[i] + p->k_end[i] * (fabs(delta) - p->d_lim[i]), delta);
}

/* Adds the modules' passive forces at (qpos, qvel) to qfrc; tau_out (n) gets the transmitted
 * torques when not NULL. */
void hdf_eval(const hdf_params* p, const double* qpos, const double* qvel, double* qfrc,
              double* tau_out) {
  int n = p->n;
  double Qq[HDF_MAXN];
  for (int i = 0; i < n; i++) {
    double q = 0.0, v = 0.0;
    for (int j = 0; j < n; j++) {
      q += p->T[i * HDF_MAXN + j] * qpos[p->link_qadr[j]];
      v += p->T[i * HDF_MAXN + j] * qvel[p->link_dadr[j]];
    }
    double th = qpos[p->rotor_qadr[i]], w = qvel[p->rotor_dadr[i]];
    double tau = hdf_simulator_torque(p, i, th / p->N[i] - q);
    if (tau_out) tau_out[i] = tau;
    double s = p->vscale[i];
    double fr = -tau / p->N[i] - p->motor_viscous[i] * w
                - p->motor_coulomb[i] * tanh(w / p->mvscale[i]);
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

/* The mjcb_passive callback. */
void hdf_passive(const mjModel* m, mjData* d) {
  for (int k = 0; k < HDF_MAXMODELS; k++) {
    if (reg_model[k] == m) {
      const hdf_params* p = reg_params[k];
      if (p) hdf_eval(p, d->qpos, d->qvel, d->qfrc_passive, NULL);
      return;
    }
  }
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
