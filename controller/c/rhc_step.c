/*
 * The robust RHC step in C: see rhc_step.h. Every formula follows the Python law it
 * mirrors (controller/rhc.py, base.py, predictor.py, error_model.py, trajectory.py,
 * limits.py), in the same order, so that both give the same command to solver precision.
 */
#include "rhc_step.h"

#include <math.h>
#include <stddef.h>

#include "osqp.h"
#include "rhc_layout_data.h"
#include "workspace.h"

#define SERIES_BELOW 1e-2  /* |x| below which f1, f2, f3 use their Taylor series */
#define SPEED_EPS 1e-9     /* m/s: below this the reference stands still */
#define SINC_SERIES_BELOW 1e-4 /* |half-turn| in rad below which sin(h)/h is 1 - h^2/6 */
#define GUARD_EPS 1e-12    /* a guard that moves a command less than this has not changed it */
#define TWO_PI 6.283185307179586
#define PI 3.141592653589793

static rhc_config config;
static int ready;

/* the robustness filter's corrected model pose (predictor.FilteredStart) */
static int filter_known;
static double filter_at;
static double filter_pose[3];

/* the last good plan, for the fallback when a solve fails */
static int plan_known;
static int plan_next;
static double last_plan[RHC_NU][2];

/* the heading held where the reference stands still */
static double last_heading;

/* this step's problem, written into the generated solver */
static double a_coo[RHC_NNZ_A];
static double a_csc[RHC_NNZ_A];
static double q_vec[RHC_NZ];
static double lower[RHC_NROWS];
static double upper[RHC_NROWS];
static double phi[RHC_H][3][3];
static double gam[RHC_H][3][2];
static double feedforward[RHC_NU][2];
static double times[RHC_H + 1];  /* the measurement instant, then the horizon's grid */
static double ref_x[RHC_H + 1], ref_y[RHC_H + 1], ref_theta[RHC_H + 1], ref_v[RHC_H + 1], ref_w[RHC_H + 1];
static int cold;

static double wrap_angle(double angle) {
  double r = fmod(angle + PI, TWO_PI);
  if (r < 0.0) r += TWO_PI;
  return r - PI;
}

/* x, y and their first two derivatives at time t (Eqs. 19-21 take them from here) */
static void derivatives(double t, double d[6]) {
  switch (config.trajectory) {
    case RHC_EIGHT: {
      const double a = 4 * PI / 30, b = 2 * PI / 30;
      const double sa = sin(a * t), ca = cos(a * t), sb = sin(b * t), cb = cos(b * t);
      d[0] = 0.8 * sa; d[1] = sb; d[2] = 0.8 * a * ca; d[3] = b * cb;
      d[4] = -0.8 * a * a * sa; d[5] = -b * b * sb;
      break;
    }
    case RHC_CIRCLE: {
      const double b = 2 * PI / 30;
      const double s = sin(b * t), c = cos(b * t);
      d[0] = 1.5 * c; d[1] = 1.5 * s; d[2] = -1.5 * b * s; d[3] = 1.5 * b * c;
      d[4] = -1.5 * b * b * c; d[5] = -1.5 * b * b * s;
      break;
    }
    default:
      d[0] = config.line_vx * t; d[1] = config.line_vy * t; d[2] = config.line_vx; d[3] = config.line_vy;
      d[4] = 0.0; d[5] = 0.0;
  }
  d[0] += config.offset_x;
  d[1] += config.offset_y;
}

/* The reference pose and inputs at times[0 .. n-1] (Eqs. 19-21); before t = 0 it stands at its start. */
static void sample_reference(int n) {
  for (int i = 0; i < n; ++i) {
    const double t = times[i];
    const int before = t < 0.0;
    double d[6];
    derivatives(before ? 0.0 : t, d);
    const double speed_sq = d[2] * d[2] + d[3] * d[3];
    const double speed = sqrt(speed_sq);
    double heading;
    if (speed > SPEED_EPS) {
      heading = atan2(d[3], d[2]) + (config.reverse ? PI : 0.0);
      last_heading = heading;
      ref_w[i] = (d[2] * d[5] - d[3] * d[4]) / speed_sq;
    } else {
      heading = last_heading;
      ref_w[i] = 0.0;
    }
    ref_x[i] = d[0];
    ref_y[i] = d[1];
    ref_theta[i] = heading;
    ref_v[i] = (config.reverse ? -1.0 : 1.0) * speed;
    if (before) {
      ref_v[i] = 0.0;
      ref_w[i] = 0.0;
    }
  }
}

/* e = Rot(theta) (q_r - q), heading wrapped (Eq. 12) */
static void tracking_error(const double pose[3], double rx, double ry, double rtheta, double e[3]) {
  const double dx = rx - pose[0], dy = ry - pose[1];
  const double c = cos(pose[2]), s = sin(pose[2]);
  e[0] = c * dx + s * dy;
  e[1] = -s * dx + c * dy;
  e[2] = wrap_angle(rtheta - pose[2]);
}

/* the exact solution of Eq. 7 under constant (v, w) for dt: the chord v dt sin(h)/h along
   the mid heading, h = w dt / 2 (controller/kinematics.py) */
static void integrate_unicycle(double pose[3], double v, double w, double dt) {
  const double half = 0.5 * w * dt;
  const double chord = v * dt * (fabs(half) < SINC_SERIES_BELOW ? 1.0 - half * half / 6.0 : sin(half) / half);
  const double mid = pose[2] + half;
  pose[0] += chord * cos(mid);
  pose[1] += chord * sin(mid);
  pose[2] += w * dt;
}

/* The pose at `until` from `pose` at t through the moves (CommandHistory.replay). */
static void replay(const rhc_input *in, double pose[3], double t, double until) {
  double v = in->before_v, w = in->before_w, seg_start = t;
  for (int i = 0; i < in->n_moves; ++i) {
    const rhc_move *m = &in->moves[i];
    if (m->at_s <= t) {
      v = m->v;
      w = m->w;
      continue;
    }
    if (m->at_s >= until) break;
    if (m->at_s > seg_start) {
      integrate_unicycle(pose, v, w, m->at_s - seg_start);
      seg_start = m->at_s;
    }
    v = m->v;
    w = m->w;
  }
  integrate_unicycle(pose, v, w, until - seg_start);
}

/* The pose the prediction starts from (FilteredStart.start), into start[3]. */
static void filtered_start(const rhc_input *in, double tau, double t, const double pose[3], double start[3]) {
  if (tau == 0.0) {
    start[0] = pose[0]; start[1] = pose[1]; start[2] = pose[2];
    return;
  }
  if (!filter_known || filter_at < in->known_from_s) {
    filter_known = 1;
    filter_at = t;
    filter_pose[0] = pose[0]; filter_pose[1] = pose[1]; filter_pose[2] = pose[2];
  } else if (t > filter_at) {
    double model[3] = {filter_pose[0], filter_pose[1], filter_pose[2]};
    replay(in, model, filter_at, t);
    const double alpha = 1.0 - exp(-(t - filter_at) / tau);
    const double heading_error = remainder(pose[2] - model[2], TWO_PI);
    filter_pose[0] = model[0] + alpha * (pose[0] - model[0]);
    filter_pose[1] = model[1] + alpha * (pose[1] - model[1]);
    filter_pose[2] = model[2] + alpha * heading_error;
    filter_at = t;
  }
  start[0] = filter_pose[0]; start[1] = filter_pose[1]; start[2] = filter_pose[2];
}

/* f1 = sin x / x, f2 = (1 - cos x)/x^2, f3 = (x - sin x)/x^3, by their series near 0 */
static void f123(double x, double *f1, double *f2, double *f3) {
  if (fabs(x) < SERIES_BELOW) {
    const double x2 = x * x;
    *f1 = 1 - x2 / 6 * (1 - x2 / 20 * (1 - x2 / 42));
    *f2 = 0.5 - x2 / 24 * (1 - x2 / 30 * (1 - x2 / 56));
    *f3 = 1.0 / 6 - x2 / 120 * (1 - x2 / 42 * (1 - x2 / 72));
    return;
  }
  const double s = sin(x);
  *f1 = s / x;
  *f2 = (1 - cos(x)) / (x * x);
  *f3 = (x - s) / (x * x * x);
}

/* Phi_j = exp(A_c Ts) and Gamma_j = integral_0^Ts exp(A_c s) ds B_c (Eqs. 27-29, delay-free grid) */
static void discretise(double ts) {
  for (int j = 0; j < RHC_H; ++j) {
    const double v_r = ref_v[j + 1], w_r = ref_w[j + 1];
    const double x = w_r * ts;
    double f1, f2, f3;
    f123(x, &f1, &f2, &f3);
    const double c = cos(x), s = sin(x);
    phi[j][0][0] = c; phi[j][0][1] = s; phi[j][0][2] = v_r * ts * x * f2;
    phi[j][1][0] = -s; phi[j][1][1] = c; phi[j][1][2] = v_r * ts * f1;
    phi[j][2][0] = 0.0; phi[j][2][1] = 0.0; phi[j][2][2] = 1.0;
    gam[j][0][0] = -ts * f1; gam[j][0][1] = -v_r * w_r * pow(ts, 3) * f3;
    gam[j][1][0] = w_r * ts * ts * f2; gam[j][1][1] = -v_r * ts * ts * f2;
    gam[j][2][0] = 0.0; gam[j][2][1] = -ts;
  }
}

/* This step's values in the fixed pattern (TrackingQp.update, single-input layout). */
static void fill_problem(const double e0[3], double prev_v, double prev_w) {
  int k = RHC_PHI_SLOT;
  for (int j = 1; j < RHC_H; ++j)
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) a_coo[k++] = phi[j][a][b];
  k = RHC_GAMMA_SLOT;
  for (int j = 0; j < RHC_H; ++j)
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 2; ++b) a_coo[k++] = gam[j][a][b];
  for (int i = 0; i < RHC_NNZ_A; ++i) a_csc[i] = a_coo[rhc_csc_from_coo[i]];
  for (int j = 0; j < RHC_H; ++j)
    for (int a = 0; a < 3; ++a) q_vec[3 * j + a] = rhc_q_target[j][a] * e0[a];
  for (int a = 0; a < 3; ++a) {
    const double rhs = -(phi[0][a][0] * e0[0] + phi[0][a][1] * e0[1] + phi[0][a][2] * e0[2]);
    lower[a] = rhs;
    upper[a] = rhs;
  }
  for (int r = 3; r < RHC_NX; ++r) {
    lower[r] = 0.0;
    upper[r] = 0.0;
  }
  const double half = 0.5 * config.track_width, wheel = config.wheel_v_max;
  const double dv = config.accel_max * config.sample_time_s, dw = config.ang_accel_max * config.sample_time_s;
  for (int i = 0; i < RHC_NU; ++i) {
    double *lo = &lower[RHC_NX + RHC_ROWS_PER_INPUT * i], *hi = &upper[RHC_NX + RHC_ROWS_PER_INPUT * i];
    const double ffv = feedforward[i][0], ffw = feedforward[i][1];
    lo[0] = -config.v_max - ffv; hi[0] = config.v_max - ffv;
    lo[1] = -config.w_max - ffw; hi[1] = config.w_max - ffw;
    lo[2] = -wheel - (ffv + half * ffw); hi[2] = wheel - (ffv + half * ffw);
    lo[3] = -wheel - (ffv - half * ffw); hi[3] = wheel - (ffv - half * ffw);
    if (i == 0) {
      lo[4] = prev_v - dv - ffv; hi[4] = prev_v + dv - ffv;
      lo[5] = prev_w - dw - ffw; hi[5] = prev_w + dw - ffw;
    } else {
      const double step_v = ffv - feedforward[i - 1][0], step_w = ffw - feedforward[i - 1][1];
      lo[4] = -dv - step_v; hi[4] = dv - step_v;
      lo[5] = -dw - step_w; hi[5] = dw - step_w;
    }
  }
}

/* Curvature-preserving saturation with the wheel polytope (Eqs. 51-53). */
static void saturate(double *v, double *w) {
  const double half = 0.5 * config.track_width * *w;
  double sigma = 1.0;
  const double ratios[3] = {fabs(*v) / config.v_max, fabs(*w) / config.w_max,
                            (fabs(*v) + fabs(half)) / config.wheel_v_max};
  for (int i = 0; i < 3; ++i)
    if (ratios[i] > sigma) sigma = ratios[i];
  *v /= sigma;
  *w /= sigma;
}

/* The last guard: finite, saturated, acceleration-limited. Returns 1 if it changed (v, w):
 * a command that is not finite becomes the previous one, and that is a change. */
static int guard_command(double *v, double *w, double prev_v, double prev_w) {
  const double in_v = *v, in_w = *w;
  double out_v = in_v, out_w = in_w;
  const int finite = isfinite(out_v) && isfinite(out_w);
  if (!finite) {
    out_v = prev_v;
    out_w = prev_w;
  }
  saturate(&out_v, &out_w);
  const double dv = out_v - prev_v, dw = out_w - prev_w, ts = config.sample_time_s;
  double scale = 1.0;
  if (fabs(dv) > config.accel_max * ts && config.accel_max * ts / fabs(dv) < scale)
    scale = config.accel_max * ts / fabs(dv);
  if (fabs(dw) > config.ang_accel_max * ts && config.ang_accel_max * ts / fabs(dw) < scale)
    scale = config.ang_accel_max * ts / fabs(dw);
  out_v = prev_v + scale * dv;
  out_w = prev_w + scale * dw;
  *v = out_v;
  *w = out_w;
  return !finite || fabs(out_v - in_v) > GUARD_EPS || fabs(out_w - in_w) > GUARD_EPS;
}

int rhc_init(const rhc_config *c) {
  if (c->trajectory < RHC_EIGHT || c->trajectory > RHC_LINE) return RHC_BAD_TRAJECTORY;
  if (!(c->sample_time_s > 0.0)) return RHC_BAD_SAMPLE_TIME;
  if (!(c->v_max > 0.0 && c->w_max > 0.0 && c->wheel_v_max > 0.0 && c->accel_max > 0.0 &&
        c->ang_accel_max > 0.0 && c->track_width > 0.0 && c->filter_ratio >= 0.0))
    return RHC_BAD_LIMIT;
  config = *c;
  for (int i = 0; i < RHC_NNZ_A; ++i) a_coo[i] = rhc_a_coo_init[i];
  for (int i = 0; i < RHC_NZ; ++i) q_vec[i] = 0.0;
  last_heading = 0.0;
  osqp_update_rho(&solver, solver.settings->rho);
  cold = 1;
  rhc_reset();
  ready = 1;
  return RHC_OK;
}

const char *rhc_status_text(void) { return solver.info->status; }

double rhc_nearest_time(double x, double y, double around_s, double window_s) {
  const double first = fmax(around_s - window_s, 0.0);
  const long steps = (long)((around_s + window_s - first) / RHC_NEAREST_STEP_S);
  const long n = (steps > 0 ? steps : 0) + 1;
  double nearest = first, shortest = INFINITY;
  for (long i = 0; i < n; ++i) {
    const double t = first + RHC_NEAREST_STEP_S * (double)i;
    double d[6];
    derivatives(t, d);
    const double distance = hypot(d[0] - x, d[1] - y);
    if (distance < shortest) {
      shortest = distance;
      nearest = t;
    }
  }
  return nearest;
}

void rhc_reset(void) {
  filter_known = 0;
  plan_known = 0;
  plan_next = 0;
}

int rhc_step(const rhc_input *in, rhc_output *out) {
  if (!ready) return -1;
  const double ts = config.sample_time_s;
  const double pose_age = in->pose_age_s > 0.0 ? in->pose_age_s : 0.0;
  const double measured_at = in->t_s - pose_age;
  double t_pred = in->t_s;
  double pose_pred[3] = {in->pose[0], in->pose[1], in->pose[2]};
  if (!(in->delay_s == 0.0 && pose_age == 0.0)) {  /* BaseController.predicted_pose */
    const double delta = in->hidden_delay_s;
    const double from = measured_at - delta;
    double span = in->delay_s + delta;
    if (span < 0.0) span = 0.0;
    double start[3];
    filtered_start(in, config.filter_ratio * span, from, in->pose, start);
    replay(in, start, from, in->t_s + in->delay_s);
    pose_pred[0] = start[0]; pose_pred[1] = start[1]; pose_pred[2] = start[2];
    t_pred = in->t_s + in->delay_s + delta;
  }
  times[0] = measured_at;
  for (int j = 0; j < RHC_H; ++j) times[j + 1] = (double)j * ts + t_pred;
  sample_reference(RHC_H + 1);
  tracking_error(in->pose, ref_x[0], ref_y[0], ref_theta[0], out->error);
  out->ref_pose[0] = ref_x[0]; out->ref_pose[1] = ref_y[0]; out->ref_pose[2] = ref_theta[0];
  double e0[3];
  tracking_error(pose_pred, ref_x[1], ref_y[1], ref_theta[1], e0);
  out->e_pred[0] = e0[0]; out->e_pred[1] = e0[1]; out->e_pred[2] = e0[2];
  discretise(ts);
  for (int i = 0; i < RHC_NU; ++i) {
    feedforward[i][0] = ref_v[i + 1];
    feedforward[i][1] = ref_w[i + 1];
  }
  feedforward[0][0] *= cos(e0[2]);  /* Eq. 17: v_r cos e3 for the move sent now */
  fill_problem(e0, in->prev_v, in->prev_w);

  osqp_update_data_vec(&solver, q_vec, lower, upper);
  osqp_update_data_mat(&solver, OSQP_NULL, OSQP_NULL, 0, a_csc, OSQP_NULL, RHC_NNZ_A);
  if (cold) {
    osqp_cold_start(&solver);
    cold = 0;
  }
  osqp_solve(&solver);
  const OSQPFloat *z = solver.solution->x;
  const OSQPInt status_val = solver.info->status_val;
  /* with RHC_USE_CAPPED_ITERATE, a solve that used its whole budget gives its last iterate */
  int solved = status_val == OSQP_SOLVED ||
               (RHC_USE_CAPPED_ITERATE && (status_val == OSQP_MAX_ITER_REACHED || status_val == OSQP_SOLVED_INACCURATE));
  for (int i = 0; solved && i < RHC_NZ; ++i) solved = isfinite(z[i]);
  out->status = (int)status_val;
  out->iterations = (int)solver.info->iter;
  out->fallback = RHC_FALLBACK_NONE;

  double v, w;
  int n_plan = 1;
  if (solved) {
    for (int i = 0; i < RHC_NU; ++i) {
      last_plan[i][0] = feedforward[i][0] + z[RHC_NX + 2 * i];
      last_plan[i][1] = feedforward[i][1] + z[RHC_NX + 2 * i + 1];
    }
    plan_known = 1;
    plan_next = 1;
    v = last_plan[0][0];
    w = last_plan[0][1];
    n_plan = RHC_NU;
  } else if (plan_known && plan_next < RHC_NU) {
    v = last_plan[plan_next][0];
    w = last_plan[plan_next][1];
    ++plan_next;
    out->fallback = RHC_FALLBACK_PLAN;
  } else {
    v = feedforward[0][0];
    w = feedforward[0][1];
    saturate(&v, &w);
    out->fallback = RHC_FALLBACK_FEEDFORWARD;
  }
  out->guarded = guard_command(&v, &w, in->prev_v, in->prev_w);
  out->v = v;
  out->w = w;
  out->plan[0][0] = v;
  out->plan[0][1] = w;
  for (int i = 1; i < n_plan; ++i) {  /* the same guard, move after move */
    double later_v = last_plan[i][0], later_w = last_plan[i][1];
    guard_command(&later_v, &later_w, out->plan[i - 1][0], out->plan[i - 1][1]);
    out->plan[i][0] = later_v;
    out->plan[i][1] = later_w;
  }
  out->n_plan = n_plan;
  return 0;
}
