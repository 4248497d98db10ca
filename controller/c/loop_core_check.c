/*
 * The C loop core (controller_core.c) on a simulated clock, with nothing of Python: a drive
 * written here (a plan buffer, a transport delay, a watchdog, the unicycle's kinematics, its
 * heartbeat, poses and move reports as E2E-protected frames) is stepped every 10 ms, and the
 * core is called whenever it asks to be. Nothing sleeps and no clock is read. It drives the
 * core through:
 * - the start (heartbeat, latency learnt within a tick of the delay);
 * - stalls of 0.15 and 0.25 s, inside (n - 1) Ts + W + D for a plan of n moves: ridden out;
 *   a deadline a whole period behind the first call after them is skipped and counted, one
 *   less behind is served late;
 * - a stall 0.5 s beyond (n - 1) Ts + W + D: the watchdog's FAULT, cleared by the core;
 * - an operator's stop (ESTOP, then HELD): no plan goes out, the wheels stand still; then a
 *   resume, and the core rejoins the path;
 * - the end of its duration: ENDED, and the wheels left still.
 * The tracking is the drive's own pose against the closed-form eight (Section 5.3), once each
 * start and rejoin settled, and through the short stalls where the plan spans them. It runs
 * for the horizon the tree was generated for (RHC_NU moves a plan, at most rhc.plan_moves sent). Exit 0 when every check holds; otherwise each failure on stderr,
 * and exit 1.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "controller_core.h"
#include "rhc_dbc.h"
#include "rhc_params.h"

#define NODE 1
#define TS 0.1
#define TICK_S 0.01
#define DELAY_S 0.1
#define WATCHDOG_S 0.1
#define HEARTBEAT_EVERY 10 /* ticks */
#define DURATION_S 30.0
#define T0 5000.0
#define BUFFER_MAX 64
#define SETTLE_S 2.0
/* every run is the same (a simulated clock); its worst settled error was 1.77 mm at h = 4 (1.70,
   1.38 and 1.38 mm at h = 2, 10 and 20): 2.8x that */
#define SETTLED_BOUND_M 0.005
#define PI 3.14159265358979323846
#define PLAN_MOVES (RHC_NU < (int)RHC_PARAM_PLAN_MOVES ? RHC_NU : (int)RHC_PARAM_PLAN_MOVES)
#define RIDE_OUT_S ((PLAN_MOVES - 1) * TS + WATCHDOG_S + DELAY_S) /* the plan buffer's rule (docs/protocol.md) */
#define LONG_STALL_S (RIDE_OUT_S + 0.5)

typedef struct {
  double act_at, left, right, available;
  int plan;
  uint16_t stamp;
} move;

/* the drive */
static struct {
  int state, latch, faults, resumes;
  double x, y, theta, left, right;
  move inbox[BUFFER_MAX], buffer[BUFFER_MAX];
  int n_inbox, n_buffer;
  double plan_end;
  int counter[32], pose_counter;
  int watchdog_trips, moves_while_stopped;
} drive;

static double now = T0;
static rhc_core core;
static int failures;
static double worst_settled_m;

static void check(int ok, const char *what) {
  if (ok) return;
  ++failures;
  fprintf(stderr, "loop_core_check: %s\n", what);
}

/* ---- the drive's frames to the core --------------------------------------------------- */

static void to_core(int cmd, uint8_t data[8]) {
  const uint32_t id = ((uint32_t)NODE << 5) | (uint32_t)cmd;
  drive.counter[cmd] = (drive.counter[cmd] + 1) % RHC_COUNTER_MODULO;
  rhc_e2e_protect(id, data, drive.counter[cmd]);
  rhc_core_frame(&core, id, data, 8, now);
}

static void send_heartbeat(void) {
  uint8_t data[8];
  struct rhc_dbc_heartbeat_t msg;
  rhc_dbc_heartbeat_init(&msg);
  msg.state = (uint8_t)drive.state;
  msg.faults = (uint8_t)drive.faults;
  msg.latch = (uint16_t)drive.latch;
  msg.send_time = rhc_stamp(now);
  rhc_dbc_heartbeat_pack(data, &msg, 8);
  to_core(RHC_HEARTBEAT, data);
}

static void send_pose(void) {
  uint8_t data[8];
  struct rhc_dbc_pose_t pose;
  rhc_dbc_pose_init(&pose);
  pose.x = rhc_dbc_pose_x_encode(drive.x);
  pose.y = rhc_dbc_pose_y_encode(drive.y);
  pose.theta = rhc_dbc_pose_theta_encode(remainder(drive.theta, 2 * PI));
  rhc_dbc_pose_pack(data, &pose, 8);
  to_core(RHC_POSE, data);
  struct rhc_dbc_pose_time_t stamp;
  rhc_dbc_pose_time_init(&stamp);
  stamp.pose_counter = (uint8_t)drive.counter[RHC_POSE];
  stamp.sample_time = rhc_stamp(now);
  rhc_dbc_pose_time_pack(data, &stamp, 8);
  to_core(RHC_POSE_TIME, data);
}

static void send_report(const move *m) {
  uint8_t data[8];
  struct rhc_dbc_cmd_timing_t msg;
  rhc_dbc_cmd_timing_init(&msg);
  msg.plan = (uint8_t)m->plan;
  msg.act_at = m->stamp;
  msg.avail_time = rhc_stamp(m->available);
  msg.apply_time = rhc_stamp(now);
  rhc_dbc_cmd_timing_pack(data, &msg, 8);
  to_core(RHC_CMD_TIMING, data);
}

/* ---- the core's frames to the drive --------------------------------------------------- */

static int drive_receive(void *context, uint32_t id, const uint8_t data[8], double *sent_at) {
  (void)context;
  *sent_at = now;
  const int cmd = (int)(id & 0x1F);
  if (rhc_e2e_crc(id, data) != data[0]) return 0;
  if (cmd == RHC_CLEAR_ERRORS) {
    struct rhc_dbc_clear_errors_t msg;
    rhc_dbc_clear_errors_unpack(&msg, data, 8);
    if (drive.state == RHC_STATE_FAULT && msg.latch == drive.latch) drive.state = RHC_STATE_READY;
    return 0;
  }
  if (cmd != RHC_WHEEL_CMD) return 0;
  if (drive.state != RHC_STATE_READY && drive.state != RHC_STATE_RUNNING) {
    ++drive.moves_while_stopped;
    return 0;
  }
  struct rhc_dbc_wheel_cmd_t msg;
  rhc_dbc_wheel_cmd_unpack(&msg, data, 8);
  if (drive.n_inbox == BUFFER_MAX) return 0;
  move *m = &drive.inbox[drive.n_inbox++];
  m->act_at = rhc_unwrap(msg.act_at * RHC_TIME_LSB_S, now);
  m->left = rhc_dbc_wheel_cmd_left_speed_decode(msg.left_speed);
  m->right = rhc_dbc_wheel_cmd_right_speed_decode(msg.right_speed);
  m->plan = msg.plan;
  m->stamp = msg.act_at;
  m->available = now + DELAY_S;
  drive.state = RHC_STATE_RUNNING;
  return 0;
}

static double stopwatch(void *context) {
  (void)context;
  return now;
}

/* ---- the drive's loop ------------------------------------------------------------------ */

/* a move that reached the drive: it replaces the buffered moves from its instant on */
static void buffer_move(const move *m) {
  int kept = 0;
  for (int i = 0; i < drive.n_buffer; ++i)
    if (drive.buffer[i].act_at < m->act_at - 1e-6) drive.buffer[kept++] = drive.buffer[i];
  drive.n_buffer = kept;
  if (drive.n_buffer < BUFFER_MAX) drive.buffer[drive.n_buffer++] = *m;
  drive.plan_end = m->act_at + TS;
}

static void stop_wheels(void) {
  drive.left = drive.right = 0.0;
  drive.n_buffer = drive.n_inbox = 0;
}

static void drive_tick(long tick) {
  /* the kinematics over the tick, in ten sub-steps, with the wheel speeds in force */
  const double r = RHC_PARAM_WHEEL_RADIUS_M, width = RHC_PARAM_TRACK_WIDTH_M;
  const double v = r * (drive.left + drive.right) / 2, w = r * (drive.right - drive.left) / width;
  for (int i = 0; i < 10; ++i) {
    drive.x += v * cos(drive.theta) * TICK_S / 10;
    drive.y += v * sin(drive.theta) * TICK_S / 10;
    drive.theta += w * TICK_S / 10;
  }
  int kept = 0;
  for (int i = 0; i < drive.n_inbox; ++i) {
    if (drive.inbox[i].available <= now + 1e-9) buffer_move(&drive.inbox[i]);
    else drive.inbox[kept++] = drive.inbox[i];
  }
  drive.n_inbox = kept;
  if (drive.state == RHC_STATE_RUNNING) {
    kept = 0;
    for (int i = 0; i < drive.n_buffer; ++i) {
      const move *m = &drive.buffer[i];
      if (m->act_at <= now + 1e-9) {
        drive.left = m->left;
        drive.right = m->right;
        send_report(m);
      } else {
        drive.buffer[kept++] = *m;
      }
    }
    drive.n_buffer = kept;
    if (!drive.n_buffer && !drive.n_inbox && now - drive.plan_end > WATCHDOG_S) {
      drive.state = RHC_STATE_FAULT;
      ++drive.latch;
      ++drive.watchdog_trips;
      stop_wheels();
    }
  }
  send_pose();
  if (tick % HEARTBEAT_EVERY == 0) send_heartbeat();
}

/* ---- the run ---------------------------------------------------------------------------- */

static double eight_x(double t) { return 0.8 * sin(4 * PI * t / 30); }
static double eight_y(double t) { return sin(2 * PI * t / 30); }

static long tick_count;
static double due = T0;
static double settled_from = SETTLE_S; /* reference time from which the tracking is judged */

static void run_until(double until, int controller_runs) {
  while (now < until - 1e-9) {
    ++tick_count;
    now = T0 + (double)tick_count * TICK_S;
    drive_tick(tick_count);
    if (!controller_runs || isnan(due) || now < due - 1e-9) continue;
    const int driving = core.phase == RHC_PHASE_DRIVING;
    const int held = core.held_periods;
    due = rhc_core_step(&core, now);
    if (driving && !isnan(due) && core.held_periods == held && core.reference_t >= settled_from) {
      const double error = hypot(drive.x - eight_x(core.reference_t), drive.y - eight_y(core.reference_t));
      if (error > worst_settled_m) worst_settled_m = error;
    }
  }
}

/* on until the core was just called: a stall from here misses the deadlines inside it, 0.1 s on */
static void run_to_a_call(void) {
  const double was = due;
  while (due == was) run_until(now + TICK_S, 1);
}

int main(void) {
  const double a = 4 * PI / 30, b = 2 * PI / 30;
  drive.theta = atan2(b, 0.8 * a); /* on the path at t = 0 */
  drive.state = RHC_STATE_READY;
  if (rhc_core_init_law(RHC_EIGHT, 0.0, 0.0, TS) != RHC_OK) {
    fprintf(stderr, "loop_core_check: the compiled parameters are invalid\n");
    return 1;
  }
  const rhc_core_options opt = {.node = NODE, .ts = TS, .duration = DURATION_S, .plan_lead = 0.005,
                                .latency_window = 20, .latency_change_run = 5, .latency_threshold = 0.005,
                                .stale_periods = 3, .heartbeat_timeout = 10.0};
  rhc_core_init(&core, &opt, (rhc_core_io){drive_receive, stopwatch, NULL}, NULL);

  run_until(T0 + 3.0, 1);
  check(core.phase == RHC_PHASE_DRIVING, "not driving 3 s in");
  check(core.latency.learnt && fabs(core.latency.measured_s - DELAY_S) <= TICK_S + 1e-6,
        "the latency learnt is not the drive's delay, within a tick");
  const double start = core.start_s;

  /* stalls inside (h - 1) Ts, each from a call: the plan is followed. The first call after a
     stall of S comes S + one tick on: the deadline S - Ts behind it is served late (0.06 s),
     each one a whole period or more behind it is skipped, an overrun. */
  run_until(T0 + 6.0, 1);
  const int followed = (PLAN_MOVES - 1) * TS > 0.25; /* the plan spans the stalls: followed as planned */
  if (!followed) settled_from = INFINITY;
  run_to_a_call();
  int overruns = core.overruns;
  run_until(now + 0.15, 0);
  run_until(now + 1.0, 1);
  check(core.overruns == overruns, "after a stall of 0.15 s a deadline 0.06 s late was skipped, not served");
  run_to_a_call();
  overruns = core.overruns;
  run_until(now + 0.25, 0);
  run_until(now + 2.0, 1);
  check(core.overruns - overruns == 1, "after a stall of 0.25 s the deadline 0.16 s behind was not skipped");
  check(drive.watchdog_trips == 0 && drive.state == RHC_STATE_RUNNING, "the short stall tripped the watchdog");
  check(core.held_periods == 0, "the short stall held the robot");
  if (!followed) settled_from = core.reference_t;

  /* a stall beyond (h - 1) Ts + W + D: the watchdog trips, the core clears it and rejoins */
  const double long_from_t = core.reference_t;
  check(core.reference_paused_s == 0.0, "the reference stood though the robot was never held");
  run_until(now + LONG_STALL_S, 0);
  check(drive.state == RHC_STATE_FAULT && drive.watchdog_trips == 1, "the long stall did not trip the watchdog");
  settled_from = INFINITY; /* the tracking is judged again once the rejoin settled */
  run_until(now + 3.0, 1);
  check(drive.state == RHC_STATE_RUNNING && core.fault_clears == 1, "the core did not clear the FAULT and drive again");
  check(core.held_periods >= 1, "the core did not hold while the drive was in FAULT");
  /* the reference went back to where the robot stopped: the stall's last 0.5 s not driven */
  check(core.reference_paused_s > 0.5 && core.reference_t < long_from_t + LONG_STALL_S + 3.0 - 0.5,
        "the reference did not stand while the drive was stopped");
  settled_from = core.reference_t + SETTLE_S;

  /* an operator's stop: held, no plan sent, the wheels still; a resume, and it rejoins */
  run_until(now + 2.0, 1);
  drive.state = RHC_STATE_ESTOP;
  ++drive.latch;
  stop_wheels();
  send_heartbeat(); /* a change of state is told at once: any move from here on is the core's fault */
  settled_from = INFINITY;
  const int held = core.held_periods;
  run_until(now + 1.0, 1);
  drive.state = RHC_STATE_HELD; /* reset: still, until a resume */
  send_heartbeat();
  run_until(now + 1.5, 1);
  check(core.held_periods - held >= 20, "the core did not hold through the stop");
  check(drive.moves_while_stopped == 0, "the core sent moves to a stopped drive");
  check(drive.left == 0.0 && drive.right == 0.0, "the wheels turned while the drive was stopped");
  const double stopped_t = core.reference_t;
  drive.state = RHC_STATE_READY; /* the operator's resume */
  ++drive.resumes;
  send_heartbeat();
  run_until(now + 1.0, 1);
  check(drive.state == RHC_STATE_RUNNING, "the core did not drive again after the resume");
  settled_from = core.reference_t + SETTLE_S;
  run_until(now + 4.0, 1);
  check(core.reference_t > stopped_t + 4.0, "the reference did not go on after the resume");

  while (core.phase != RHC_PHASE_ENDED && now < T0 + 60.0) run_until(now + TICK_S, 1);
  check(core.phase == RHC_PHASE_ENDED && isnan(due), "the core did not end with its duration");
  check(fabs(core.loop_ended - (start + DURATION_S)) <= TS + TICK_S, "the loop did not end at its duration");
  /* the still plan acts D after the end, long before the last plan ran out and the watchdog would */
  const int trips = drive.watchdog_trips;
  run_until(now + DELAY_S + 2 * TICK_S, 0);
  check(drive.left == 0.0 && drive.right == 0.0 && drive.watchdog_trips == trips, "the wheels were not left still");
  check(worst_settled_m < SETTLED_BOUND_M, "the settled tracking error is over its bound");
  if (failures == 0)
    printf("loop_core_check: start, three stalls, a stop and the end as expected (worst settled error %.2f mm, "
           "%d overruns, %d held periods)\n", worst_settled_m * 1e3, core.overruns, core.held_periods);
  return failures == 0 ? 0 : 1;
}
