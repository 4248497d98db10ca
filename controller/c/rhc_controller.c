/*
 * rhc-controller: the controller process in C. The same protocol, the same law and the same
 * log as `rhc-hil controller` (controller/process.py), on one thread and static memory:
 *
 *   1. wait for the drive's heartbeat (READY or RUNNING);
 *   2. learn the actuation latency: a still plan every Ts, each one the drive reports is a
 *      sample (send -> the frame reached the drive);
 *   3. the loop on absolute deadlines began + k Ts: the freshest time-stamped pose, the
 *      compiled step (rhc_step.c), the plan out as numbered, time-stamped WheelCmd frames;
 *      the drive's reports retime the moves and keep the latency estimate, and D, current;
 *   4. at the end (its duration, SIGINT or SIGTERM) a still plan, log.csv and controller.json.
 *
 * Frames are packed and unpacked by the code cantools generates from bus/rhc.dbc, and carry
 * AUTOSAR E2E Profile 1. One clock: the drive's stamps are CLOCK_MONOTONIC, as in
 * `rhc-hil run --clock shared`. No key (unauthenticated frames only), and no hidden-delay
 * estimate: the step is given a hidden delay of 0.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include "can_link.h"
#include "latency.h"
#include "rhc_dbc.h"
#include "rhc_moves.h"
#include "rhc_params.h"
#include "rhc_protocol.h"
#include "rhc_step.h"
#include "timeline_step.h"

#define SAMPLES_MAX 20000
#define SENT_MAX 4096
#define STATE_BOOT 0
#define STATE_READY 1
#define STATE_RUNNING 2
#define STATE_FAULT 3
#define STATE_ESTOP 4
#define STATE_HELD 5
#define MAX_PLAN_MOVES 16
#define REJOIN_WINDOW_S 1.0 /* s: after a hold, the path is searched this far either side of where it stood */
#define REJOIN_SPAN_S 30.0  /* s: a controller that found its drive stopped searches the path's first 30 s */
#define PLAN_MODULO 16
#define CLEAR_AGAIN_S 1.0
#define KEEP_MOVES_S 1.0      /* moves kept before the replays' start, for late reports and older poses */
#define MAX_LATENCY_S 5.0

static const char *const STATE_NAMES[] = {"BOOT", "READY", "RUNNING", "FAULT", "ESTOP", "HELD"};

typedef struct {
  const char *channel;
  const char *remote;
  int node;
  const char *trajectory;
  double offset_x, offset_y;
  double ts;
  double duration;
  double initial_delay;
  double plan_lead;
  int latency_window;
  int latency_change_run;
  double latency_threshold;
  int stale_periods;
  double heartbeat_timeout;
  const char *out;
} options;

typedef struct {
  double values[SAMPLES_MAX];
  long count;
  int n;
} samples;

typedef struct {
  uint16_t stamp;
  int plan;
  double sent_s;
  double planned_s;
  int used;
} sent_move;

/* everything the process knows, in static memory */
static volatile sig_atomic_t stop_requested;
static options opt;
static can_link link_;
static timeline tl;
static latency_estimate latency;
static rhc_output step_out;
static sent_move sent[SENT_MAX];
static int sent_next;
static int send_counter[32];
static rhc_counter_state receive_counter[32];
static unsigned long frames_sent[32], frames_received[32], refused[RHC_REFUSALS];
static unsigned long frames_lost, frames_late, unmatched_reports, moves_retimed, unpaired_poses;
static samples st_latency, st_lateness, st_step, st_pose_age, st_period;

/* the feedback */
static int fw_state = -1, fw_resyncs, fw_faults, fw_latch;
/* the drive was first seen stopped or driven (ESTOP, HELD, FAULT, RUNNING): its robot is
 * somewhere on the path, and rejoins it where it passes nearest (controller/process.py) */
static int found_stopped = -1;
static int have_pose, pending_pose, pending_counter;
static double pose[3], pending[3], pose_sampled, pose_received, pending_received;

/* the loop's own */
static double delay_s, start_s = 0.0;
static int plan_number = -1, delay_updates, solver_failures, capped_solves, periods, overruns, stale_count, held_periods;
static double capped_last_t_s = NAN;  /* the time of the last solve capped at max_iter */
static int fault_clears, episode = -1;
static double clear_due;
static double prev_v, prev_w;
static double learnt_at, learning_from, loop_ended;

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void on_signal(int sig) {
  (void)sig;
  stop_requested = 1;
}

static void add_sample(samples *s, double value) {
  if (s->n < SAMPLES_MAX) s->values[s->n++] = value;
  else s->values[s->count % SAMPLES_MAX] = value;
  ++s->count;
}

static int compare(const void *a, const void *b) {
  const double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

/* the q-th percentile with linear interpolation (numpy's default), NAN when empty */
static double percentile(const samples *s, double q) {
  static double sorted[SAMPLES_MAX];
  if (s->n == 0) return NAN;
  memcpy(sorted, s->values, sizeof(double) * (size_t)s->n);
  qsort(sorted, (size_t)s->n, sizeof(double), compare);
  const double at = q / 100.0 * (s->n - 1);
  const int low = (int)floor(at);
  const int high = low + 1 < s->n ? low + 1 : low;
  return sorted[low] + (at - low) * (sorted[high] - sorted[low]);
}

static uint32_t frame_id(int cmd) { return ((uint32_t)opt.node << 5) | (uint32_t)cmd; }

/* ---- sending -------------------------------------------------------------------------- */

static void send_frame(int cmd, uint8_t data[8]) {
  const int counter = send_counter[cmd] = (send_counter[cmd] + 1) % RHC_COUNTER_MODULO;
  rhc_e2e_protect(frame_id(cmd), data, counter);
  if (can_link_send(&link_, frame_id(cmd), data, 8) == 0) ++frames_sent[cmd];
}

static void send_clear_errors(void) {
  uint8_t data[8];
  struct rhc_dbc_clear_errors_t msg;
  rhc_dbc_clear_errors_init(&msg);
  msg.latch = (uint16_t)fw_latch; /* a reset names the latch it resets */
  rhc_dbc_clear_errors_pack(data, &msg, sizeof(data));
  send_frame(RHC_CLEAR_ERRORS, data);
}

/* One numbered plan: move j, (left, right) wheel speeds, acts from first_at + j ts. */
static void send_plan(double first_at, const double wheels[][2], int count, double now) {
  plan_number = (plan_number + 1) % PLAN_MODULO;
  if (count > MAX_PLAN_MOVES) count = MAX_PLAN_MOVES;
  for (int j = 0; j < count; ++j) {
    const double planned = first_at + j * opt.ts;
    uint8_t data[8];
    const uint16_t stamp = rhc_wheel_cmd_payload(data, plan_number, count - 1 - j, wheels[j][0], wheels[j][1],
                                                 planned);
    send_frame(RHC_WHEEL_CMD, data);
    sent_move *s = &sent[sent_next];
    sent_next = (sent_next + 1) % SENT_MAX;
    s->stamp = stamp;
    s->plan = plan_number;
    s->sent_s = now;
    s->planned_s = planned;
    s->used = 0;
  }
}

static void send_still_plan(double first_at, double now) {
  static const double still[4][2] = {{0, 0}, {0, 0}, {0, 0}, {0, 0}};
  send_plan(first_at, still, 4, now);
}

/* ---- receiving ------------------------------------------------------------------------ */

/* A move report: the latency sample, and the move's actual instant on the timeline. */
static void on_report(uint16_t act_at, int plan, double avail, double apply, double received) {
  (void)received;
  for (int i = 1; i <= SENT_MAX; ++i) {
    sent_move *s = &sent[(sent_next - i + SENT_MAX) % SENT_MAX];
    if (s->used || s->stamp != act_at || s->plan != plan || s->sent_s == 0.0) continue;
    s->used = 1;
    const double sample = rhc_clock_difference(avail, s->sent_s);
    const double acted = rhc_unwrap(apply, s->planned_s);
    latency_add(&latency, sample);
    add_sample(&st_latency, sample);
    if (start_s != 0.0 && timeline_retime(&tl, s->planned_s - start_s, acted - start_s)) ++moves_retimed;
    return;
  }
  ++unmatched_reports;
}

/* whether a heartbeat shows the drive dropped the moves it held (controller/feedback.py) */
static int dropped_commands(int previous, int state) {
  if (previous < 0) return 0;
  if (state == STATE_READY && previous == STATE_RUNNING) return 1;
  return (state == STATE_BOOT || state == STATE_FAULT || state == STATE_ESTOP) && previous != state;
}

static void on_frame(uint32_t id, const uint8_t data[8], int length, double now) {
  if (length < 0) {
    ++refused[RHC_UNKNOWN_ID];
    return;
  }
  if ((int)(id >> 5) != opt.node) return;  /* another node's */
  const int cmd = (int)(id & 0x1F);
  const int accepted = cmd == RHC_HEARTBEAT || cmd == RHC_POSE || cmd == RHC_POSE_TIME || cmd == RHC_CMD_TIMING;
  if (!accepted) {
    ++refused[RHC_UNKNOWN_ID];
    return;
  }
  if (length != 8) {
    ++refused[RHC_DLC];
    return;
  }
  if (rhc_e2e_crc(id, data) != data[0]) {
    ++refused[RHC_CRC];
    return;
  }
  const int counter = data[1] & 0x0F;
  if (counter >= RHC_COUNTER_MODULO) {
    ++refused[RHC_BAD_COUNTER];
    return;
  }
  int lost, late;
  const int verdict = rhc_e2e_sequence(&receive_counter[cmd], counter, cmd == RHC_CMD_TIMING, &lost, &late);
  if (verdict != RHC_TAKEN) {
    ++refused[verdict];
    return;
  }
  frames_lost += (unsigned long)lost;
  frames_late += (unsigned long)late;
  ++frames_received[cmd];
  switch (cmd) {
    case RHC_POSE: {
      struct rhc_dbc_pose_t msg;
      rhc_dbc_pose_unpack(&msg, data, 8);
      if (pending_pose) ++unpaired_poses;
      pending_pose = 1;
      pending_counter = counter;
      pending[0] = rhc_dbc_pose_x_decode(msg.x);
      pending[1] = rhc_dbc_pose_y_decode(msg.y);
      pending[2] = rhc_dbc_pose_theta_decode(msg.theta);
      pending_received = now;
      break;
    }
    case RHC_POSE_TIME: {
      struct rhc_dbc_pose_time_t msg;
      rhc_dbc_pose_time_unpack(&msg, data, 8);
      if (pending_pose && pending_counter == msg.pose_counter) {
        memcpy(pose, pending, sizeof(pose));
        pose_received = pending_received;
        pose_sampled = rhc_dbc_pose_time_sample_time_decode(msg.sample_time);
        have_pose = 1;
        pending_pose = 0;
      }
      break;
    }
    case RHC_HEARTBEAT: {
      struct rhc_dbc_heartbeat_t msg;
      rhc_dbc_heartbeat_unpack(&msg, data, 8);
      const int state = msg.state <= STATE_HELD ? msg.state : -1;
      if (dropped_commands(fw_state, state)) ++fw_resyncs;
      fw_state = state;
      fw_faults = msg.faults;
      fw_latch = msg.latch;
      if (found_stopped < 0 && state >= 0)
        found_stopped = state == STATE_ESTOP || state == STATE_HELD || state == STATE_FAULT || state == STATE_RUNNING;
      break;
    }
    default: {
      struct rhc_dbc_cmd_timing_t msg;
      rhc_dbc_cmd_timing_unpack(&msg, data, 8);
      on_report(msg.act_at, msg.plan, rhc_dbc_cmd_timing_avail_time_decode(msg.avail_time),
                rhc_dbc_cmd_timing_apply_time_decode(msg.apply_time), now);
    }
  }
}

/* Take every frame that arrives until `until` (monotonic). Returns -1 if the link went. */
static int pump(double until) {
  for (;;) {
    uint32_t id;
    uint8_t data[8];
    int length;
    int got;
    while ((got = can_link_receive(&link_, &id, data, &length)) == 1) on_frame(id, data, length, now_s());
    if (got < 0) return -1;
    const double left = until - now_s();
    if (left <= 0 || stop_requested) return 0;
    can_link_wait(&link_, left);
  }
}

/* The latency estimate's news: D follows it. */
static void fold_reports(void) {
  double planned;
  if (latency_update(&latency, delay_s - opt.plan_lead, &planned)) {
    delay_s = planned + opt.plan_lead;
    ++delay_updates;
  }
  if (latency.learnt && learnt_at == 0.0) learnt_at = now_s();
}

/* The safety policy (controller/firmware_policy.py): whether to hold this period. */
static int hold_for(int state, double now) {
  if (state == STATE_ESTOP || state == STATE_HELD) {
    if (episode != state) {
      printf("rhc-controller: firmware node %d is %s: waiting for the operator\n", opt.node, STATE_NAMES[state]);
      fflush(stdout); /* an operator's terminal, or a pipe, sees it now */
    }
    episode = state;
    return 1;
  }
  if (state == STATE_FAULT) {
    if (episode != STATE_FAULT) {
      episode = STATE_FAULT;
      ++fault_clears;
      clear_due = now;
    }
    if (now >= clear_due) {
      send_clear_errors();
      clear_due = now + CLEAR_AGAIN_S;
    }
    return 1;
  }
  if (episode >= 0 && (state == STATE_READY || state == STATE_RUNNING)) {
    if (episode != STATE_FAULT) {
      printf("rhc-controller: firmware node %d is %s again: driving\n", opt.node, STATE_NAMES[state]);
      fflush(stdout);
    }
    episode = -1;
  }
  return 0;
}

/* ---- the phases ------------------------------------------------------------------------ */

static int wait_for_firmware(void) {
  const double deadline = now_s() + opt.heartbeat_timeout;
  while (!stop_requested) {
    if (pump(now_s() + 0.05) < 0) return -1;
    const double now = now_s();
    const int held = hold_for(fw_state, now);
    if (!held && (fw_state == STATE_READY || fw_state == STATE_RUNNING)) return 0;
    if (now > deadline && !(episode == STATE_ESTOP || episode == STATE_HELD)) {
      fprintf(stderr, "rhc-controller: error: no heartbeat from firmware node %d within %.0f s: is "
                      "`rhc-hil firmware` running on this bus?\n", opt.node, opt.heartbeat_timeout);
      return -1;
    }
  }
  return 0;
}

static int learn_latency(void) {
  const double patience = opt.heartbeat_timeout + 2 * MAX_LATENCY_S;
  learning_from = now_s();
  double deadline = learning_from + patience;
  while (!latency.learnt && !stop_requested) {
    const double now = now_s();
    if (now > deadline) {
      fprintf(stderr, "rhc-controller: error: no move reports from firmware node %d within %.0f s: its "
                      "actuation latency cannot be measured\n", opt.node, patience);
      return -1;
    }
    fold_reports();
    if (hold_for(fw_state, now)) deadline = now + patience;
    else send_still_plan(now, now);
    if (pump(now + opt.ts) < 0) return -1;
  }
  if (latency.learnt)
    printf("rhc-controller: latency learnt: %.1f ms (spread %.1f ms) after %.2f s\n", latency.measured_s * 1e3,
           latency.spread_s * 1e3, learnt_at - learning_from);
  return 0;
}

static FILE *open_log(void) {
  if (!opt.out) return NULL;
  mkdir(opt.out, 0755);
  char path[4096];
  snprintf(path, sizeof(path), "%s/log.csv", opt.out);
  FILE *log = fopen(path, "w");
  if (log)
    fputs("t,stale,x,y,theta,x_ref,y_ref,theta_ref,pose_age_s,lateness_s,e1,e2,e3,v,w,wheel_left,wheel_right,"
          "plan_moves,delay_s,hidden_delay_s,qp_iterations,solve_time_us,step_time_us,fallback,torque_left,"
          "torque_right\n", log);
  return log;
}

static void wheel_speeds(double v, double w, double wheels[2]) {
  const double half = 0.5 * w * RHC_PARAM_TRACK_WIDTH_M;
  wheels[0] = (v - half) / RHC_PARAM_WHEEL_RADIUS_M;
  wheels[1] = (v + half) / RHC_PARAM_WHEEL_RADIUS_M;
}

static int run_loop(void) {
  static const char *const fallbacks[] = {"", "plan", "feedforward"};
  FILE *log = open_log();
  const double ts = opt.ts;
  const double began = now_s();
  start_s = began + delay_s;
  const double end = opt.duration > 0 ? start_s + opt.duration : INFINITY;
  double previous_tick = 0.0, held_since = -1.0;
  long k = 0;
  double last_flush = began;
  while (!stop_requested) {
    const double deadline = began + (double)k * ts;
    if (deadline > end + 1e-9) break;
    if (pump(deadline) < 0) {
      fprintf(stderr, "rhc-controller: error: the bus went away\n");
      if (log) fclose(log);
      return -1;
    }
    if (stop_requested) break;
    const double tick = now_s();
    add_sample(&st_lateness, tick - deadline);
    if (previous_tick > 0.0) add_sample(&st_period, tick - previous_tick);
    previous_tick = tick;
    fold_reports();
    static int resyncs_handled;
    if (fw_resyncs != resyncs_handled) {  /* the drive dropped its plan: forget it too */
      resyncs_handled = fw_resyncs;
      rhc_reset();
      timeline_clear(&tl);
      prev_v = prev_w = 0.0;
      memset(sent, 0, sizeof(sent));
    }
    if (found_stopped > 0 && k == 0) held_since = tick; /* found stopped: rejoin from where it stands */
    if (hold_for(fw_state, tick)) {
      ++held_periods;
      if (held_since < 0) held_since = tick;
      /* a held period's row, as the Python controller's: the reference's instant, standing still */
      if (log) fprintf(log, "%.6f,1,,,,,,,,%.6f,,,,,,,,,,,,,,,,\n", held_since - start_s, tick - deadline);
    } else {
      const int stale = !have_pose || tick - pose_received > opt.stale_periods * ts;
      if (held_since >= 0) {  /* the robot rejoins its path from where it stopped (controller/process.py) */
        const double stood = held_since - start_s;
        const double around = found_stopped > 0 ? REJOIN_SPAN_S / 2 : stood;
        const double window = found_stopped > 0 ? REJOIN_SPAN_S / 2 : REJOIN_WINDOW_S;
        const double rejoin = stale ? stood : rhc_nearest_time(pose[0], pose[1], around, window) - delay_s;
        found_stopped = 0;
        start_s = tick - rejoin;
        held_since = -1.0;
      }
      const double t = tick - start_s;
      double wheels[RHC_NU][2];
      int n_plan;
      double first_at;
      if (stale) {
        ++stale_count;
        rhc_reset();
        timeline_clear(&tl);
        prev_v = prev_w = 0.0;
        for (int j = 0; j < 4; ++j) wheels[j][0] = wheels[j][1] = 0.0;
        n_plan = 4;
        first_at = tick + delay_s;
        if (log) fprintf(log, "%.6f,1,,,,,,,,%.6f,,,,0,0,0,0,4,%.6f,,,,,,0,0\n", t, tick - deadline, delay_s);
      } else {
        const double sampled = rhc_unwrap(pose_sampled, pose_received);
        const double pose_age = tick - sampled;
        add_sample(&st_pose_age, pose_age);
        rhc_input in;
        in.t_s = t;
        memcpy(in.pose, pose, sizeof(pose));
        in.pose_age_s = pose_age;
        in.delay_s = delay_s;
        in.hidden_delay_s = 0.0;
        in.prev_v = prev_v;
        in.prev_w = prev_w;
        const double step_began = now_s();
        timeline_step(&tl, &in, &step_out);
        const double step_s = now_s() - step_began;
        add_sample(&st_step, step_s);
        if (step_out.fallback) ++solver_failures;
        else if (step_out.status != RHC_STATUS_SOLVED) {
          ++capped_solves;
          capped_last_t_s = t;
        }
        prev_v = step_out.v;
        prev_w = step_out.w;
        n_plan = step_out.n_plan;
        timeline_record(&tl, t + delay_s, step_out.v, step_out.w);
        timeline_record_plan(&tl, t + delay_s, ts, step_out.plan, n_plan);
        for (int j = 0; j < n_plan; ++j) wheel_speeds(step_out.plan[j][0], step_out.plan[j][1], wheels[j]);
        first_at = start_s + t + delay_s;
        if (log)
          fprintf(log, "%.6f,0,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6g,%.6g,%.6g,%.6f,%.6f,%.6f,%.6f,%d,%.6f,,"
                       "%d,%.1f,%.1f,%s,0,0\n",
                  t, pose[0], pose[1], pose[2], step_out.ref_pose[0], step_out.ref_pose[1], step_out.ref_pose[2],
                  pose_age, tick - deadline, step_out.error[0], step_out.error[1], step_out.error[2], step_out.v,
                  step_out.w, wheels[0][0], wheels[0][1], n_plan, delay_s, step_out.iterations, step_s * 1e6,
                  step_s * 1e6, fallbacks[step_out.fallback]);
      }
      send_plan(first_at, (const double(*)[2])wheels, n_plan, now_s());
    }
    if (log && tick - last_flush > 0.9) {  /* a killed process loses at most a second of rows */
      fflush(log);
      last_flush = tick;
    }
    ++periods;
    long next = (long)floor((now_s() - began) / ts) + 1;
    if (next < k + 1) next = k + 1;
    overruns += (int)(next - (k + 1));
    k = next;
  }
  loop_ended = now_s();
  for (int i = 0; i < 2; ++i) send_still_plan(now_s() + delay_s, now_s());
  if (log) fclose(log);
  return 0;
}

/* ---- the summary ---------------------------------------------------------------------- */

static void json_number(FILE *f, const char *name, double value, int last) {
  if (isfinite(value)) fprintf(f, "  \"%s\": %.9g%s\n", name, value, last ? "" : ",");
  else fprintf(f, "  \"%s\": null%s\n", name, last ? "" : ",");
}

static void json_counts(FILE *f, const char *name, const unsigned long *counts, int n, const char *const *names,
                        int by_cmd) {
  static const char *const cmd_names[32] = {
      [RHC_HEARTBEAT] = "Heartbeat", [RHC_POSE] = "Pose", [RHC_POSE_TIME] = "PoseTime",
      [RHC_WHEEL_CMD] = "WheelCmd", [RHC_CMD_TIMING] = "CmdTiming", [RHC_CLEAR_ERRORS] = "ClearErrors"};
  fprintf(f, "  \"%s\": {", name);
  int first = 1;
  for (int i = by_cmd ? 0 : 1; i < n; ++i) {
    const char *label = by_cmd ? cmd_names[i] : names[i];
    if (!counts[i] || !label) continue;
    fprintf(f, "%s\"%s\": %lu", first ? "" : ", ", label, counts[i]);
    first = 0;
  }
  fprintf(f, "},\n");
}

static void write_summary(void) {
  if (!opt.out) return;
  char path[4096];
  snprintf(path, sizeof(path), "%s/controller.json", opt.out);
  FILE *f = fopen(path, "w");
  if (!f) {
    fprintf(stderr, "rhc-controller: error: cannot write %s: %s\n", path, strerror(errno));
    return;
  }
  fprintf(f, "{\n  \"mode\": \"robust\",\n  \"solver\": \"c-controller\",\n  \"trajectory\": \"%s\",\n",
          opt.trajectory);
  fprintf(f, "  \"node\": %d,\n  \"clock\": \"shared\",\n  \"horizon\": %d,\n", opt.node, RHC_H);
  json_number(f, "sample_time_s", opt.ts, 0);
  json_number(f, "start_monotonic_s", start_s, 0);
  json_number(f, "loop_ended_monotonic_s", loop_ended, 0);
  json_number(f, "delay_s", delay_s, 0);
  json_number(f, "latency_measured_s", latency.learnt ? latency.measured_s : NAN, 0);
  json_number(f, "latency_spread_s", latency.learnt ? latency.spread_s : NAN, 0);
  json_number(f, "latency_learnt_after_s", learnt_at ? learnt_at - learning_from : NAN, 0);
  json_number(f, "plan_lead_s", opt.plan_lead, 0);
  json_number(f, "latency_s_p50", percentile(&st_latency, 50), 0);
  json_number(f, "latency_s_p99", percentile(&st_latency, 99), 0);
  json_number(f, "latency_samples", (double)st_latency.count, 0);
  json_number(f, "delay_updates", delay_updates, 0);
  json_number(f, "periods", periods, 0);
  json_number(f, "overruns", overruns, 0);
  json_number(f, "stale_periods", stale_count, 0);
  json_number(f, "held_periods", held_periods, 0);
  json_number(f, "lateness_s_p50", percentile(&st_lateness, 50), 0);
  json_number(f, "lateness_s_p99", percentile(&st_lateness, 99), 0);
  json_number(f, "step_time_us_p50", percentile(&st_step, 50) * 1e6, 0);
  json_number(f, "step_time_us_p99", percentile(&st_step, 99) * 1e6, 0);
  json_number(f, "pose_age_s_p50", percentile(&st_pose_age, 50), 0);
  json_number(f, "pose_age_s_p99", percentile(&st_pose_age, 99), 0);
  json_number(f, "moves_retimed", (double)moves_retimed, 0);
  json_number(f, "unmatched_reports", (double)unmatched_reports, 0);
  json_number(f, "unpaired_poses", (double)unpaired_poses, 0);
  json_number(f, "send_failures", (double)link_.send_failures, 0);
  json_number(f, "solver_failures", solver_failures, 0);
  json_number(f, "capped_solves", capped_solves, 0);
  json_number(f, "capped_last_t_s", capped_last_t_s, 0);
  json_number(f, "fault_clears", fault_clears, 0);
  json_number(f, "firmware_plan_drops", fw_resyncs, 0);
  json_number(f, "frames_lost", (double)frames_lost, 0);
  json_number(f, "frames_late", (double)frames_late, 0);
  json_counts(f, "frames_sent", frames_sent, 32, NULL, 1);
  json_counts(f, "frames_received", frames_received, 32, NULL, 1);
  json_counts(f, "frames_rejected", refused, RHC_REFUSALS, rhc_refusal_names, 0);
  fprintf(f, "  \"firmware_faults\": %d\n}\n", fw_faults);
  fclose(f);
}

/* ---- the command line ------------------------------------------------------------------ */

static int usage(const char *why) {
  fprintf(stderr, "rhc-controller: error: %s (see --help)\n", why);
  return 2;
}

static int number(const char *text, double low, double high, double *out) {
  char *end;
  errno = 0;
  const double value = strtod(text, &end);
  if (errno || end == text || *end || !isfinite(value) || value < low || value > high) return -1;
  *out = value;
  return 0;
}

static int parse(int argc, char **argv) {
  opt.node = 1;
  opt.trajectory = "eight";
  opt.ts = 0.1;
  opt.plan_lead = 0.005;
  opt.latency_window = 20;
  opt.latency_change_run = 5;
  opt.latency_threshold = 0.005;
  opt.stale_periods = 3;
  opt.heartbeat_timeout = 10.0;
  for (int i = 1; i < argc; ++i) {
    const char *name = argv[i];
    if (!strcmp(name, "--help")) {
      printf("usage: rhc-controller (--channel IFNAME | --remote HOST:PORT) [--node N] [--trajectory eight|circle|"
             "line] [--offset DX,DY] [--ts S] [--duration S] [--initial-delay S] [--plan-lead S] [--latency-window N]"
             " [--latency-change-run N] [--latency-threshold S] [--stale-periods N] [--heartbeat-timeout S] "
             "[--out DIR]\n");
      exit(0);
    }
    if (i + 1 >= argc) return usage("an option without its value");
    const char *value = argv[++i];
    double x;
    char why[256];
    snprintf(why, sizeof(why), "%s: not a valid value: %s", name, value);
    if (!strcmp(name, "--channel")) opt.channel = value;
    else if (!strcmp(name, "--remote")) opt.remote = value;
    else if (!strcmp(name, "--trajectory")) {
      if (strcmp(value, "eight") && strcmp(value, "circle") && strcmp(value, "line"))
        return usage("--trajectory: the C controller drives eight, circle or line");
      opt.trajectory = value;
    } else if (!strcmp(name, "--offset")) {
      if (sscanf(value, "%lf,%lf", &opt.offset_x, &opt.offset_y) != 2 || !isfinite(opt.offset_x) ||
          !isfinite(opt.offset_y))
        return usage(why);
    } else if (!strcmp(name, "--out")) opt.out = value;
    else if (number(value, 0, 1e9, &x) < 0) return usage(why);
    else if (!strcmp(name, "--node")) {
      if (x < 1 || x > 63 || x != floor(x)) return usage(why);
      opt.node = (int)x;
    } else if (!strcmp(name, "--ts")) {
      if (x < 0.01 || x > 0.1) return usage("--ts: the control period must be 0.01 .. 0.1 s");
      opt.ts = x;
    } else if (!strcmp(name, "--duration")) opt.duration = x;
    else if (!strcmp(name, "--initial-delay")) opt.initial_delay = x;
    else if (!strcmp(name, "--plan-lead")) opt.plan_lead = x;
    else if (!strcmp(name, "--latency-window")) {
      if (x < 3 || x > LATENCY_WINDOW_MAX || x != floor(x)) return usage(why);
      opt.latency_window = (int)x;
    } else if (!strcmp(name, "--latency-change-run")) {
      if (x != floor(x) || x > LATENCY_WINDOW_MAX) return usage(why);
      opt.latency_change_run = (int)x;
    } else if (!strcmp(name, "--latency-threshold")) {
      if (!(x > 0)) return usage(why);
      opt.latency_threshold = x;
    } else if (!strcmp(name, "--stale-periods")) {
      if (x < 1 || x != floor(x)) return usage(why);
      opt.stale_periods = (int)x;
    } else if (!strcmp(name, "--heartbeat-timeout")) {
      if (!(x > 0)) return usage(why);
      opt.heartbeat_timeout = x;
    } else {
      snprintf(why, sizeof(why), "unknown option %s", name);
      return usage(why);
    }
  }
  if (!opt.channel == !opt.remote) return usage("give one bus: --channel IFNAME (SocketCAN) or --remote HOST:PORT");
  return 0;
}

/* the node's 32 ids, but those of the feedback that only observers use (WheelState,
   Encoder, Torques), in aligned blocks: protocol.node_filters */
static int node_filters(can_link_filter filters[CAN_LINK_FILTERS_MAX]) {
  const int skipped[] = {RHC_WHEEL_STATE, RHC_ENCODER, RHC_TORQUES};
  int n = 0, cmd = 0;
  while (cmd < 32) {
    int skip = 0;
    for (int i = 0; i < 3; ++i) skip |= cmd == skipped[i];
    if (skip) {
      ++cmd;
      continue;
    }
    int size = 1;
    for (;;) {
      const int bigger = 2 * size;
      if (cmd % bigger || cmd + bigger > 32) break;
      int clear = 1;
      for (int i = 0; i < 3; ++i) clear &= !(skipped[i] >= cmd && skipped[i] < cmd + bigger);
      if (!clear) break;
      size = bigger;
    }
    filters[n].id = ((uint32_t)opt.node << 5) | (uint32_t)cmd;
    filters[n].mask = 0x7FFu & ~(uint32_t)(size - 1);
    ++n;
    cmd += size;
  }
  return n;
}

int main(int argc, char **argv) {
  const int parsed = parse(argc, argv);
  if (parsed) return parsed;
  rhc_config config;
  memset(&config, 0, sizeof(config));
  config.trajectory = !strcmp(opt.trajectory, "eight") ? RHC_EIGHT : !strcmp(opt.trajectory, "circle") ? RHC_CIRCLE
                                                                                                         : RHC_LINE;
  config.line_vx = RHC_PARAM_LINE_SPEED;
  config.offset_x = opt.offset_x;
  config.offset_y = opt.offset_y;
  config.sample_time_s = opt.ts;
  config.v_max = RHC_PARAM_V_MAX;
  config.w_max = RHC_PARAM_W_MAX;
  config.wheel_v_max = RHC_PARAM_WHEEL_RADIUS_M * RHC_PARAM_WHEEL_SPEED_MAX;
  config.accel_max = RHC_PARAM_ACCEL_MAX;
  config.ang_accel_max = RHC_PARAM_ANG_ACCEL_MAX;
  config.track_width = RHC_PARAM_TRACK_WIDTH_M;
  config.filter_ratio = RHC_PARAM_FILTER_RATIO;
  if (rhc_init(&config) != RHC_OK) return usage("the compiled parameters are invalid");
  timeline_init(&tl);
  tl.retain_s = KEEP_MOVES_S;
  latency_init(&latency, opt.latency_window, opt.latency_threshold, opt.latency_change_run);
  delay_s = opt.initial_delay + opt.plan_lead;
  struct sigaction action;
  memset(&action, 0, sizeof(action));
  action.sa_handler = on_signal;
  sigaction(SIGINT, &action, NULL);
  sigaction(SIGTERM, &action, NULL);
  can_link_filter filters[CAN_LINK_FILTERS_MAX];
  const int n_filters = node_filters(filters);
  char error[512];
  int opened;
  if (opt.remote) {
    char host[256];
    int port;
    if (sscanf(opt.remote, "%255[^:]:%d", host, &port) != 2 || port <= 0 || port > 65535)
      return usage("--remote: give HOST:PORT");
    opened = can_link_open_remote(&link_, host, port, filters, n_filters, error, sizeof(error));
  } else {
    opened = can_link_open_socketcan(&link_, opt.channel, filters, n_filters, error, sizeof(error));
  }
  if (opened < 0) {
    fprintf(stderr, "rhc-controller: error: %s\n", error);
    return 2;
  }
  fprintf(stderr, "rhc-controller: unauthenticated: E2E only, any node on the bus can drive the robot\n");
  int code = 0;
  if (wait_for_firmware() < 0 || learn_latency() < 0 || (!stop_requested && run_loop() < 0)) code = 2;
  write_summary();
  can_link_close(&link_);
  fflush(stdout);
  return code;
}
