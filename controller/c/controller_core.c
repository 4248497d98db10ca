/*
 * The C controller's loop core (controller_core.h): the phases of controller/process.py,
 * each call at the instant it is given.
 */
#include "controller_core.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "rhc_dbc.h"
#include "rhc_moves.h"
#include "rhc_params.h"
#include "timeline_step.h"

#define KEEP_MOVES_S 1.0 /* moves kept before the replays' start, for late reports and older poses */
#define STILL_MOVES 4

const char *const rhc_state_names[6] = {"BOOT", "READY", "RUNNING", "FAULT", "ESTOP", "HELD"};

static void add_sample(rhc_samples *s, double value) {
  if (s->n < RHC_SAMPLES_MAX) s->values[s->n++] = value;
  else s->values[s->count % RHC_SAMPLES_MAX] = value;
  ++s->count;
}

static int compare(const void *a, const void *b) {
  const double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

double rhc_percentile(const rhc_samples *s, double q) {
  static double sorted[RHC_SAMPLES_MAX];
  if (s->n == 0) return NAN;
  memcpy(sorted, s->values, sizeof(double) * (size_t)s->n);
  qsort(sorted, (size_t)s->n, sizeof(double), compare);
  const double at = q / 100.0 * (s->n - 1);
  const int low = (int)floor(at);
  const int high = low + 1 < s->n ? low + 1 : low;
  return sorted[low] + (at - low) * (sorted[high] - sorted[low]);
}

int rhc_core_init_law(int trajectory, double offset_x, double offset_y, double ts) {
  rhc_config config;
  memset(&config, 0, sizeof(config));
  config.trajectory = trajectory;
  config.line_vx = RHC_PARAM_LINE_SPEED;
  config.offset_x = offset_x;
  config.offset_y = offset_y;
  config.sample_time_s = ts;
  config.v_max = RHC_PARAM_V_MAX;
  config.w_max = RHC_PARAM_W_MAX;
  config.wheel_v_max = RHC_PARAM_WHEEL_RADIUS_M * RHC_PARAM_WHEEL_SPEED_MAX;
  config.accel_max = RHC_PARAM_ACCEL_MAX;
  config.ang_accel_max = RHC_PARAM_ANG_ACCEL_MAX;
  config.track_width = RHC_PARAM_TRACK_WIDTH_M;
  config.filter_ratio = RHC_PARAM_FILTER_RATIO;
  return rhc_init(&config);
}

void rhc_core_init(rhc_core *c, const rhc_core_options *opt, rhc_core_io io, FILE *log) {
  memset(c, 0, sizeof(*c));
  c->opt = *opt;
  c->io = io;
  c->log = log;
  c->phase = RHC_PHASE_FIRMWARE;
  timeline_init(&c->tl);
  c->tl.retain_s = KEEP_MOVES_S;
  latency_init(&c->latency, opt->latency_window, opt->latency_threshold, opt->latency_change_run);
  c->delay_s = opt->initial_delay + opt->plan_lead;
  c->fw_state = -1;
  c->found_stopped = -1;
  c->plan_number = -1;
  c->episode = -1;
  c->capped_last_t_s = NAN;
  c->waiting_since = c->driving_began = NAN;
  c->held_since = -1.0;
}

static uint32_t frame_id(const rhc_core *c, int cmd) { return ((uint32_t)c->opt.node << 5) | (uint32_t)cmd; }

static void fail(rhc_core *c, const char *why) {
  snprintf(c->error, sizeof(c->error), "%s", why);
  c->phase = RHC_PHASE_FAILED;
}

/* ---- sending ---------------------------------------------------------------------------- */

/* One frame, E2E-protected; 0 and the instant it went out, or -1 (counted). */
static int send_frame(rhc_core *c, int cmd, uint8_t data[8], double *sent_at) {
  const int counter = c->send_counter[cmd] = (c->send_counter[cmd] + 1) % RHC_COUNTER_MODULO;
  rhc_e2e_protect(frame_id(c, cmd), data, counter);
  if (c->io.send(c->io.context, frame_id(c, cmd), data, sent_at) == 0) {
    ++c->frames_sent[cmd];
    return 0;
  }
  ++c->send_failures;
  return -1;
}

static void send_clear_errors(rhc_core *c) {
  uint8_t data[8];
  double sent_at;
  struct rhc_dbc_clear_errors_t msg;
  rhc_dbc_clear_errors_init(&msg);
  msg.latch = (uint16_t)c->fw_latch; /* a reset names the latch it resets */
  rhc_dbc_clear_errors_pack(data, &msg, sizeof(data));
  send_frame(c, RHC_CLEAR_ERRORS, data, &sent_at);
}

/* One numbered plan: move j, (left, right) wheel speeds, acts from first_at + j ts; each move
   remembered with its frame's send instant, for its report. */
static void send_plan(rhc_core *c, double first_at, const double wheels[][2], int count) {
  c->plan_number = (c->plan_number + 1) % RHC_PLAN_MODULO;
  if (count > (int)RHC_PARAM_PLAN_MOVES) count = (int)RHC_PARAM_PLAN_MOVES; /* rhc.plan_moves, at most 16 */
  for (int j = 0; j < count; ++j) {
    const double planned = first_at + j * c->opt.ts;
    uint8_t data[8];
    double sent_at;
    const uint16_t stamp = rhc_wheel_cmd_payload(data, c->plan_number, count - 1 - j, wheels[j][0], wheels[j][1],
                                                 planned);
    if (send_frame(c, RHC_WHEEL_CMD, data, &sent_at) < 0) continue;
    rhc_sent_move *s = &c->sent[c->sent_next];
    c->sent_next = (c->sent_next + 1) % RHC_SENT_MAX;
    ++c->moves_sent;
    s->stamp = stamp;
    s->plan = c->plan_number;
    s->sent_s = sent_at;
    s->planned_s = planned;
    s->used = 0;
  }
}

static void send_still_plan(rhc_core *c, double first_at) {
  static const double still[STILL_MOVES][2] = {{0, 0}, {0, 0}, {0, 0}, {0, 0}};
  send_plan(c, first_at, still, STILL_MOVES);
}

/* ---- receiving -------------------------------------------------------------------------- */

/* A move report: the latency sample, and the move's actual instant on the timeline. */
static void on_report(rhc_core *c, uint16_t act_at, int plan, double avail, double apply) {
  for (int i = 1; i <= RHC_SENT_MAX; ++i) {
    rhc_sent_move *s = &c->sent[(c->sent_next - i + RHC_SENT_MAX) % RHC_SENT_MAX];
    if (s->used || s->stamp != act_at || s->plan != plan || s->sent_s == 0.0) continue;
    s->used = 1;
    const double sample = rhc_clock_difference(avail, s->sent_s);
    const double acted = rhc_unwrap(apply, s->planned_s);
    latency_add(&c->latency, sample);
    add_sample(&c->st_latency, sample);
    if (c->start_s != 0.0 && timeline_retime(&c->tl, s->planned_s - c->start_s, acted - c->start_s))
      ++c->moves_retimed;
    return;
  }
  ++c->unmatched_reports;
}

/* whether a heartbeat shows the drive dropped the moves it held (controller/feedback.py) */
static int dropped_commands(int previous, int state) {
  if (previous < 0) return 0;
  if (state == RHC_STATE_READY && previous == RHC_STATE_RUNNING) return 1;
  return (state == RHC_STATE_BOOT || state == RHC_STATE_FAULT || state == RHC_STATE_ESTOP) && previous != state;
}

void rhc_core_frame(rhc_core *c, uint32_t id, const uint8_t *data, int length, double now) {
  if (length < 0) {
    ++c->refused[RHC_UNKNOWN_ID];
    return;
  }
  if ((int)(id >> 5) != c->opt.node) return; /* another node's */
  const int cmd = (int)(id & 0x1F);
  const int accepted = cmd == RHC_HEARTBEAT || cmd == RHC_POSE || cmd == RHC_POSE_TIME || cmd == RHC_CMD_TIMING;
  if (!accepted) {
    ++c->refused[RHC_UNKNOWN_ID];
    return;
  }
  if (length != 8) {
    ++c->refused[RHC_DLC];
    return;
  }
  if (rhc_e2e_crc(id, data) != data[0]) {
    ++c->refused[RHC_CRC];
    return;
  }
  const int counter = data[1] & 0x0F;
  if (counter >= RHC_COUNTER_MODULO) {
    ++c->refused[RHC_BAD_COUNTER];
    return;
  }
  int lost, late;
  const int verdict = rhc_e2e_sequence(&c->receive_counter[cmd], counter, cmd == RHC_CMD_TIMING, &lost, &late);
  if (verdict != RHC_TAKEN) {
    ++c->refused[verdict];
    return;
  }
  c->frames_lost += (unsigned long)lost;
  c->frames_late += (unsigned long)late;
  ++c->frames_received[cmd];
  switch (cmd) {
    case RHC_POSE: {
      struct rhc_dbc_pose_t msg;
      rhc_dbc_pose_unpack(&msg, data, 8);
      if (c->pending_pose) ++c->unpaired_poses;
      c->pending_pose = 1;
      c->pending_counter = counter;
      c->pending[0] = rhc_dbc_pose_x_decode(msg.x);
      c->pending[1] = rhc_dbc_pose_y_decode(msg.y);
      c->pending[2] = rhc_dbc_pose_theta_decode(msg.theta);
      c->pending_received = now;
      break;
    }
    case RHC_POSE_TIME: {
      struct rhc_dbc_pose_time_t msg;
      rhc_dbc_pose_time_unpack(&msg, data, 8);
      if (c->pending_pose && c->pending_counter == msg.pose_counter) {
        memcpy(c->pose, c->pending, sizeof(c->pose));
        c->pose_received = c->pending_received;
        c->pose_sampled = rhc_dbc_pose_time_sample_time_decode(msg.sample_time);
        c->have_pose = 1;
        c->pending_pose = 0;
      }
      break;
    }
    case RHC_HEARTBEAT: {
      struct rhc_dbc_heartbeat_t msg;
      rhc_dbc_heartbeat_unpack(&msg, data, 8);
      const int state = msg.state <= RHC_STATE_HELD ? msg.state : -1;
      if (dropped_commands(c->fw_state, state)) ++c->fw_resyncs;
      c->fw_state = state;
      c->fw_faults = msg.faults;
      c->fw_latch = msg.latch;
      if (c->found_stopped < 0 && state >= 0)
        c->found_stopped = state == RHC_STATE_ESTOP || state == RHC_STATE_HELD || state == RHC_STATE_FAULT || state == RHC_STATE_RUNNING;
      break;
    }
    default: {
      struct rhc_dbc_cmd_timing_t msg;
      rhc_dbc_cmd_timing_unpack(&msg, data, 8);
      on_report(c, msg.act_at, msg.plan, rhc_dbc_cmd_timing_avail_time_decode(msg.avail_time),
                rhc_dbc_cmd_timing_apply_time_decode(msg.apply_time));
    }
  }
}

/* ---- the safety policy and the latency --------------------------------------------------- */

/* The latency estimate's news: D follows it. */
static void fold_reports(rhc_core *c, double now) {
  double planned;
  if (latency_update(&c->latency, c->delay_s - c->opt.plan_lead, &planned)) {
    c->delay_s = planned + c->opt.plan_lead;
    ++c->delay_updates;
  }
  if (c->latency.learnt && c->learnt_at == 0.0) c->learnt_at = now;
}

/* The safety policy (controller/firmware_policy.py): whether to hold this period. */
static int hold_for(rhc_core *c, int state, double now) {
  if (state == RHC_STATE_ESTOP || state == RHC_STATE_HELD) {
    if (c->episode != state) {
      printf("rhc-controller: firmware node %d is %s: waiting for the operator\n", c->opt.node,
             rhc_state_names[state]);
      fflush(stdout); /* an operator's terminal, or a pipe, sees it now */
    }
    c->episode = state;
    return 1;
  }
  if (state == RHC_STATE_FAULT) {
    if (c->episode != RHC_STATE_FAULT) {
      c->episode = RHC_STATE_FAULT;
      ++c->fault_clears;
      c->clear_due = now;
    }
    if (now >= c->clear_due) {
      send_clear_errors(c);
      c->clear_due = now + RHC_CLEAR_AGAIN_S;
    }
    return 1;
  }
  if (c->episode >= 0 && (state == RHC_STATE_READY || state == RHC_STATE_RUNNING)) {
    if (c->episode != RHC_STATE_FAULT) {
      printf("rhc-controller: firmware node %d is %s again: driving\n", c->opt.node, rhc_state_names[state]);
      fflush(stdout);
    }
    c->episode = -1;
  }
  return 0;
}

/* ---- the phases ------------------------------------------------------------------------- */

static double await_firmware(rhc_core *c, double now) {
  if (isnan(c->waiting_since)) c->waiting_since = now;
  const int held = hold_for(c, c->fw_state, now);
  if (!held && (c->fw_state == RHC_STATE_READY || c->fw_state == RHC_STATE_RUNNING)) {
    c->phase = RHC_PHASE_LEARNING;
    return now;
  }
  if (now - c->waiting_since > c->opt.heartbeat_timeout && !(c->episode == RHC_STATE_ESTOP || c->episode == RHC_STATE_HELD)) {
    char why[256];
    snprintf(why, sizeof(why), "no heartbeat from firmware node %d within %.0f s: is `rhc-hil firmware` running "
             "on this bus?", c->opt.node, c->opt.heartbeat_timeout);
    fail(c, why);
    return NAN;
  }
  return now + RHC_FIRMWARE_POLL_S;
}

static double learn(rhc_core *c, double now) {
  const double patience = c->opt.heartbeat_timeout + 2 * RHC_MAX_LATENCY_S;
  if (c->learning_from == 0.0) {
    c->learning_from = now;
    c->learning_deadline = now + patience;
    c->learning_moves_from = c->moves_sent;
  }
  if (c->latency.n == 0 && c->moves_sent - c->learning_moves_from > RHC_SENT_MAX) {
    /* a report is matched to its move by what the controller remembers: none can be now */
    char why[256];
    snprintf(why, sizeof(why), "no move report from firmware node %d came back within the %d moves the controller "
             "remembers (%.1f s at Ts = %g s): the latency is longer; lower rhc.plan_moves or raise --ts",
             c->opt.node, RHC_SENT_MAX, now - c->learning_from, c->opt.ts);
    fail(c, why);
    return NAN;
  }
  if (c->latency.learnt) {
    printf("rhc-controller: latency learnt: %.1f ms (spread %.1f ms) after %.2f s\n", c->latency.measured_s * 1e3,
           c->latency.spread_s * 1e3, c->learnt_at - c->learning_from);
    c->phase = RHC_PHASE_DRIVING;
    return now;
  }
  if (now > c->learning_deadline) {
    char why[256];
    snprintf(why, sizeof(why), "no move reports from firmware node %d within %.0f s: its actuation latency "
             "cannot be measured", c->opt.node, patience);
    fail(c, why);
    return NAN;
  }
  fold_reports(c, now);
  if (hold_for(c, c->fw_state, now)) c->learning_deadline = now + patience;
  else send_still_plan(c, now);
  return now + c->opt.ts;
}

static void wheel_speeds(double v, double w, double wheels[2]) {
  const double half = 0.5 * w * RHC_PARAM_TRACK_WIDTH_M;
  wheels[0] = (v - half) / RHC_PARAM_WHEEL_RADIUS_M;
  wheels[1] = (v + half) / RHC_PARAM_WHEEL_RADIUS_M;
}

static void forget_plan(rhc_core *c) {
  rhc_reset();
  timeline_clear(&c->tl);
  c->prev_v = c->prev_w = 0.0;
}

/* Period k at `tick`, its deadline `deadline`: feedback, hold or rejoin, the step, the plan out. */
static void period(rhc_core *c, double tick, double deadline) {
  static const char *const fallbacks[] = {"", "plan", "feedforward"};
  const double ts = c->opt.ts;
  FILE *log = c->log;
  add_sample(&c->st_lateness, tick - deadline);
  if (c->previous_tick > 0.0) add_sample(&c->st_period, tick - c->previous_tick);
  c->previous_tick = tick;
  fold_reports(c, tick);
  if (c->fw_resyncs != c->resyncs_handled) { /* the drive dropped its plan: forget it too */
    c->resyncs_handled = c->fw_resyncs;
    forget_plan(c);
    memset(c->sent, 0, sizeof(c->sent));
  }
  if (c->found_stopped > 0 && c->k == 0) c->held_since = tick; /* found stopped: rejoin from where it stands */
  if (hold_for(c, c->fw_state, tick)) {
    ++c->held_periods;
    if (c->held_since < 0) c->held_since = tick;
    /* a held period's row, as the Python controller's: the reference's instant, standing still */
    if (log) fprintf(log, "%.6f,1,,,,,,,,%.6f,,,,,,,,,,,,,,,,\n", c->held_since - c->start_s, tick - deadline);
    return;
  }
  const int stale = !c->have_pose || tick - c->pose_received > c->opt.stale_periods * ts;
  if (c->held_since >= 0) { /* the robot rejoins its path from where it stopped (controller/process.py) */
    const double stood = c->held_since - c->start_s;
    const double around = c->found_stopped > 0 ? RHC_REJOIN_SPAN_S / 2 : stood;
    const double window = c->found_stopped > 0 ? RHC_REJOIN_SPAN_S / 2 : RHC_REJOIN_WINDOW_S;
    const double rejoin = stale ? stood : rhc_nearest_time(c->pose[0], c->pose[1], around, window) - c->delay_s;
    c->found_stopped = 0;
    c->reference_paused_s += (tick - c->held_since) - (rejoin - stood);
    c->start_s = tick - rejoin;
    c->held_since = -1.0;
  }
  const double t = c->reference_t = tick - c->start_s;
  double wheels[RHC_NU > STILL_MOVES ? RHC_NU : STILL_MOVES][2]; /* a plan, or a still one */
  int n_plan;
  double first_at;
  if (stale) {
    ++c->stale_count;
    forget_plan(c);
    for (int j = 0; j < STILL_MOVES; ++j) wheels[j][0] = wheels[j][1] = 0.0;
    n_plan = STILL_MOVES;
    first_at = tick + c->delay_s;
    if (log) fprintf(log, "%.6f,1,,,,,,,,%.6f,,,,0,0,0,0,4,%.6f,,,,,,0,0\n", t, tick - deadline, c->delay_s);
  } else {
    const double sampled = rhc_unwrap(c->pose_sampled, c->pose_received);
    const double pose_age = tick - sampled;
    add_sample(&c->st_pose_age, pose_age);
    rhc_input in;
    in.t_s = t;
    memcpy(in.pose, c->pose, sizeof(c->pose));
    in.pose_age_s = pose_age;
    in.delay_s = c->delay_s;
    in.hidden_delay_s = 0.0;
    in.prev_v = c->prev_v;
    in.prev_w = c->prev_w;
    rhc_output *out = &c->step_out;
    const double step_began = c->io.stopwatch(c->io.context);
    timeline_step(&c->tl, &in, out);
    const double step_s = c->io.stopwatch(c->io.context) - step_began;
    add_sample(&c->st_step, step_s);
    if (out->fallback) ++c->solver_failures;
    else if (out->status != RHC_STATUS_SOLVED) {
      ++c->capped_solves;
      c->capped_last_t_s = t;
    }
    c->prev_v = out->v;
    c->prev_w = out->w;
    n_plan = out->n_plan;
    timeline_record(&c->tl, t + c->delay_s, out->v, out->w);
    timeline_record_plan(&c->tl, t + c->delay_s, ts, out->plan, n_plan);
    for (int j = 0; j < n_plan; ++j) wheel_speeds(out->plan[j][0], out->plan[j][1], wheels[j]);
    first_at = c->start_s + t + c->delay_s;
    if (log)
      fprintf(log, "%.6f,0,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6g,%.6g,%.6g,%.6f,%.6f,%.6f,%.6f,%d,%.6f,,"
                   "%d,%.1f,%.1f,%s,0,0\n",
              t, c->pose[0], c->pose[1], c->pose[2], out->ref_pose[0], out->ref_pose[1], out->ref_pose[2], pose_age,
              tick - deadline, out->error[0], out->error[1], out->error[2], out->v, out->w, wheels[0][0],
              wheels[0][1], n_plan, c->delay_s, out->iterations, step_s * 1e6, step_s * 1e6,
              fallbacks[out->fallback]);
  }
  send_plan(c, first_at, (const double(*)[2])wheels, n_plan);
}

static void end(rhc_core *c, double now) {
  c->loop_ended = now;
  c->phase = RHC_PHASE_ENDED;
  for (int i = 0; i < 2; ++i) send_still_plan(c, now + c->delay_s); /* leave the wheels still */
}

/* One period, due at driving_began + k Ts. Called a whole period or more after its deadline,
   the deadlines passed are skipped (each an overrun) and the latest runs now. */
static double drive(rhc_core *c, double now) {
  const double ts = c->opt.ts;
  if (isnan(c->driving_began)) {
    /* the reference starts (t = 0) when the first move can act, D after the first period */
    c->driving_began = c->last_flush = now;
    c->start_s = now + c->delay_s;
    c->end_s = c->opt.duration > 0 ? c->start_s + c->opt.duration : INFINITY;
  }
  const long behind = (long)floor((now - c->driving_began) / ts + 1e-9) - c->k;
  if (behind > 0) {
    c->overruns += (int)behind;
    c->k += behind;
  }
  const double deadline = c->driving_began + (double)c->k * ts;
  if (deadline > c->end_s + 1e-9) {
    end(c, now);
    return NAN;
  }
  period(c, now, deadline);
  if (c->log && now - c->last_flush > 0.9) { /* a killed process loses at most a second of rows */
    fflush(c->log);
    c->last_flush = now;
  }
  ++c->periods;
  ++c->k;
  return c->driving_began + (double)c->k * ts;
}

double rhc_core_step(rhc_core *c, double now) {
  switch (c->phase) {
    case RHC_PHASE_FIRMWARE: return await_firmware(c, now);
    case RHC_PHASE_LEARNING: return learn(c, now);
    case RHC_PHASE_DRIVING: return drive(c, now);
    default: return NAN;
  }
}

void rhc_core_stop(rhc_core *c, double now) {
  if (c->phase == RHC_PHASE_DRIVING) end(c, now);
}
