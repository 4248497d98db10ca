/*
 * rhc-controller: the controller process in C. The same protocol, the same law and the same
 * log as `rhc-hil controller` (controller/process.py), on one thread and static memory. Its
 * loop core (controller_core.c) goes through the phases:
 *
 *   1. wait for the drive's heartbeat (READY or RUNNING);
 *   2. learn the actuation latency: a still plan every Ts, each one the drive reports is a
 *      sample (send -> the frame reached the drive);
 *   3. the loop on absolute deadlines began + k Ts: the freshest time-stamped pose, the
 *      compiled step (rhc_step.c), the plan out as numbered, time-stamped WheelCmd frames;
 *      the drive's reports retime the moves and keep the latency estimate, and D, current;
 *   4. at the end (its duration, SIGINT or SIGTERM) a still plan.
 *
 * This file is the shell around it: the command line, the bus, the clock (CLOCK_MONOTONIC),
 * reading frames until the core is due, then log.csv and controller.json. Frames are packed
 * and unpacked by the code cantools generates from bus/rhc.dbc, and carry AUTOSAR E2E Profile
 * 1. One clock: the drive's stamps are CLOCK_MONOTONIC, as in `rhc-hil run --clock shared`.
 * No key (unauthenticated frames only), and no hidden-delay estimate: the step is given a
 * hidden delay of 0.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include "can_link.h"
#include "controller_core.h"
#include "rhc_params.h"

typedef struct {
  const char *channel;
  const char *remote;
  rhc_core_options core;
  const char *trajectory;
  double offset_x, offset_y;
  const char *out;
} options;

/* --realtime and --cpu (rhc_hil/runtime/realtime.py): the loop at SCHED_FIFO from its first
   driving period, memory locked, and back at normal priority if it runs away */
static struct {
  int priority;  /* 0: not asked */
  int required;
  int cpu;       /* -1: any */
  int granted;
  double behind_since, demoted_at;
} rt = {0, 0, -1, 0, NAN, NAN};

static volatile sig_atomic_t stop_requested;
static options opt;
static can_link link_;
static rhc_core core; /* everything the loop knows, in static memory */

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void on_signal(int sig) {
  (void)sig;
  stop_requested = 1;
}

/* the core's frames out: on the link, stamped as they go */
static int send_on_link(void *context, uint32_t id, const uint8_t data[8], double *sent_at) {
  (void)context;
  *sent_at = now_s();
  return can_link_send(&link_, id, data, 8);
}

static double stopwatch(void *context) {
  (void)context;
  return now_s();
}

/* Hand the core every frame that arrives until `until` (monotonic). Returns -1 if the link went. */
static int pump(double until) {
  for (;;) {
    uint32_t id;
    uint8_t data[8];
    int length;
    int got;
    while ((got = can_link_receive(&link_, &id, data, &length)) == 1) rhc_core_frame(&core, id, data, length, now_s());
    if (got < 0) return -1;
    const double left = until - now_s();
    if (left <= 0 || stop_requested) return 0;
    can_link_wait(&link_, left);
  }
}

static FILE *open_log(void) {
  if (!opt.out) return NULL;
  mkdir(opt.out, 0755);
  char path[4096];
  snprintf(path, sizeof(path), "%s/log.csv", opt.out);
  FILE *log = fopen(path, "w");
  if (log) fputs(RHC_LOG_COLUMNS "\n", log);
  return log;
}

#define NOT_PRIVILEGED "not privileged for SCHED_FIFO (CAP_SYS_NICE or an rtprio limit)"

/* --realtime=require, before anything starts: whether SCHED_FIFO can be had (the thread is left as it was) */
static int realtime_possible(void) {
  struct sched_param before, param = {.sched_priority = rt.priority};
  const int policy = sched_getscheduler(0);
  sched_getparam(0, &before);
  if (sched_setscheduler(0, SCHED_FIFO, &param) != 0) return 0;
  sched_setscheduler(0, policy, &before);
  return 1;
}

/* the loop's thread (the process's only one) to its CPU and SCHED_FIFO, its memory locked; one line */
static void enter_realtime(void) {
  if (rt.cpu >= 0) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(rt.cpu, &set);
    if (sched_setaffinity(0, sizeof(set), &set) != 0)
      fprintf(stderr, "rhc-controller: --cpu %d: %s: the loop runs on any CPU\n", rt.cpu, strerror(errno));
  }
  if (!rt.priority) return;
  const struct sched_param param = {.sched_priority = rt.priority};
  if (sched_setscheduler(0, SCHED_FIFO, &param) != 0) {
    fprintf(stderr, "rhc-controller: realtime: " NOT_PRIVILEGED "; the loop runs at normal priority\n");
    return;
  }
  rt.granted = 1;
  const int locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
  char where[32] = "";
  if (rt.cpu >= 0) snprintf(where, sizeof(where), " on CPU %d", rt.cpu);
  fprintf(stderr, "rhc-controller: realtime: the loop thread at SCHED_FIFO %d%s, memory %s%s%s\n", rt.priority, where,
          locked ? "locked" : "not locked (", locked ? "" : strerror(errno), locked ? "" : ")");
}

/* one driving period ended at `ended`, past the next deadline (`behind`) or not: behind for
   RHC_RUNAWAY_S in a row, the loop goes back to normal priority and says so */
static void note_period(double ended, int behind) {
  if (!rt.granted || !isnan(rt.demoted_at)) return;
  if (!behind) {
    rt.behind_since = NAN;
    return;
  }
  if (isnan(rt.behind_since)) rt.behind_since = ended;
  if (ended - rt.behind_since < RHC_RUNAWAY_S) return;
  rt.demoted_at = ended;
  const struct sched_param normal = {.sched_priority = 0};
  sched_setscheduler(0, SCHED_OTHER, &normal);
  fprintf(stderr, "rhc-controller: realtime: the loop missed its deadlines for %g s in a row: back to normal "
          "priority, so that it cannot starve the host\n", RHC_RUNAWAY_S);
}

/* The shell's loop: read the bus until the core is due, call it with the time. 0 when it
   ended (its duration, or a signal), -1 with one line on stderr when it failed. */
static int serve(void) {
  double due = now_s();
  int entered = 0;
  while (!stop_requested) {
    if (pump(due) < 0) {
      fprintf(stderr, "rhc-controller: error: the bus went away\n");
      return -1;
    }
    if (stop_requested) break;
    const int driving = core.phase == RHC_PHASE_DRIVING;
    if (driving && !entered) {
      enter_realtime(); /* before the first deadline: locking the memory takes a while */
      entered = 1;
    }
    due = rhc_core_step(&core, now_s());
    if (driving && !isnan(due)) {
      const double ended = now_s();
      note_period(ended, ended > due);
    }
    if (core.phase == RHC_PHASE_FAILED) {
      fprintf(stderr, "rhc-controller: error: %s\n", core.error);
      return -1;
    }
    if (core.phase == RHC_PHASE_ENDED) return 0;
  }
  rhc_core_stop(&core, now_s());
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
  fprintf(f, "  \"node\": %d,\n  \"clock\": \"shared\",\n  \"horizon\": %d,\n", opt.core.node, RHC_H);
  json_number(f, "sample_time_s", opt.core.ts, 0);
  json_number(f, "start_monotonic_s", core.start_s, 0);
  json_number(f, "loop_ended_monotonic_s", core.loop_ended, 0);
  json_number(f, "delay_s", core.delay_s, 0);
  json_number(f, "latency_measured_s", core.latency.learnt ? core.latency.measured_s : NAN, 0);
  json_number(f, "latency_spread_s", core.latency.learnt ? core.latency.spread_s : NAN, 0);
  json_number(f, "latency_learnt_after_s", core.learnt_at ? core.learnt_at - core.learning_from : NAN, 0);
  json_number(f, "plan_lead_s", opt.core.plan_lead, 0);
  json_number(f, "latency_s_p50", rhc_percentile(&core.st_latency, 50), 0);
  json_number(f, "latency_s_p99", rhc_percentile(&core.st_latency, 99), 0);
  json_number(f, "latency_samples", (double)core.st_latency.count, 0);
  json_number(f, "delay_updates", core.delay_updates, 0);
  json_number(f, "periods", core.periods, 0);
  json_number(f, "overruns", core.overruns, 0);
  json_number(f, "stale_periods", core.stale_count, 0);
  json_number(f, "held_periods", core.held_periods, 0);
  json_number(f, "reference_paused_s", core.reference_paused_s, 0);
  json_number(f, "lateness_s_p50", rhc_percentile(&core.st_lateness, 50), 0);
  json_number(f, "lateness_s_p99", rhc_percentile(&core.st_lateness, 99), 0);
  json_number(f, "step_time_us_p50", rhc_percentile(&core.st_step, 50) * 1e6, 0);
  json_number(f, "step_time_us_p99", rhc_percentile(&core.st_step, 99) * 1e6, 0);
  json_number(f, "pose_age_s_p50", rhc_percentile(&core.st_pose_age, 50), 0);
  json_number(f, "pose_age_s_p99", rhc_percentile(&core.st_pose_age, 99), 0);
  json_number(f, "moves_retimed", (double)core.moves_retimed, 0);
  json_number(f, "unmatched_reports", (double)core.unmatched_reports, 0);
  json_number(f, "unpaired_poses", (double)core.unpaired_poses, 0);
  json_number(f, "send_failures", (double)core.send_failures, 0);
  json_number(f, "solver_failures", core.solver_failures, 0);
  json_number(f, "capped_solves", core.capped_solves, 0);
  json_number(f, "capped_last_t_s", core.capped_last_t_s, 0);
  json_number(f, "fault_clears", core.fault_clears, 0);
  json_number(f, "firmware_plan_drops", core.fw_resyncs, 0);
  json_number(f, "frames_lost", (double)core.frames_lost, 0);
  json_number(f, "frames_late", (double)core.frames_late, 0);
  json_counts(f, "frames_sent", core.frames_sent, 32, NULL, 1);
  json_counts(f, "frames_received", core.frames_received, 32, NULL, 1);
  json_counts(f, "frames_rejected", core.refused, RHC_REFUSALS, rhc_refusal_names, 0);
  char priority[16] = "null", cpu[16] = "null", demoted[32] = "null";
  if (rt.priority) snprintf(priority, sizeof(priority), "%d", rt.priority);
  if (rt.cpu >= 0) snprintf(cpu, sizeof(cpu), "%d", rt.cpu);
  if (!isnan(rt.demoted_at)) snprintf(demoted, sizeof(demoted), "%.9g", rt.demoted_at);
  fprintf(f, "  \"realtime\": {\"asked_priority\": %s, \"required\": %s, \"cpu\": %s, \"granted\": %s, "
          "\"demoted_at_monotonic_s\": %s},\n", priority, rt.required ? "true" : "false", cpu,
          rt.granted ? "true" : "false", demoted);
  fprintf(f, "  \"firmware_faults\": %d\n}\n", core.fw_faults);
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
  opt.core.node = 1;
  opt.trajectory = "eight";
  opt.core.ts = 0.1;
  opt.core.plan_lead = 0.005;
  opt.core.latency_window = 20;
  opt.core.latency_change_run = 5;
  opt.core.latency_threshold = 0.005;
  opt.core.stale_periods = 3;
  opt.core.heartbeat_timeout = 10.0;
  for (int i = 1; i < argc; ++i) {
    const char *name = argv[i];
    if (!strcmp(name, "--help")) {
      printf("usage: rhc-controller (--channel IFNAME | --remote HOST:PORT) [--node N] [--trajectory eight|circle|"
             "line] [--offset DX,DY] [--ts S] [--duration S] [--initial-delay S] [--plan-lead S] [--latency-window N]"
             " [--latency-change-run N] [--latency-threshold S] [--stale-periods N] [--heartbeat-timeout S] "
             "[--realtime PRIORITY|require|require:PRIORITY] [--cpu N] [--out DIR]\n");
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
    else if (!strcmp(name, "--realtime")) {
      /* PRIORITY, require (the default priority, or exit 2 without the privilege) or require:PRIORITY */
      const int required = !strcmp(value, "require") || !strncmp(value, "require:", 8);
      const char *digits = !strncmp(value, "require:", 8) ? value + 8 : required ? "" : value;
      double priority = RHC_DEFAULT_PRIORITY;
      if (*digits && (number(digits, 1, 99, &priority) < 0 || priority != floor(priority)))
        return usage("--realtime takes a priority 1-99, require or require:PRIORITY");
      rt.priority = (int)priority;
      rt.required = required;
    }
    else if (number(value, 0, 1e9, &x) < 0) return usage(why);
    else if (!strcmp(name, "--node")) {
      if (x < 1 || x > 63 || x != floor(x)) return usage(why);
      opt.core.node = (int)x;
    } else if (!strcmp(name, "--ts")) {
      if (x < RHC_TS_MIN_S || x > RHC_TS_MAX_S + 1e-12) {
        static char range[80];
        snprintf(range, sizeof range, "--ts: the control period must be %g .. %g s", RHC_TS_MIN_S, RHC_TS_MAX_S);
        return usage(range);
      }
      opt.core.ts = x;
    } else if (!strcmp(name, "--cpu")) {
      if (x != floor(x) || x >= sysconf(_SC_NPROCESSORS_CONF) || x >= CPU_SETSIZE) return usage("--cpu: no such CPU");
      rt.cpu = (int)x;
    } else if (!strcmp(name, "--duration")) opt.core.duration = x;
    else if (!strcmp(name, "--initial-delay")) opt.core.initial_delay = x;
    else if (!strcmp(name, "--plan-lead")) opt.core.plan_lead = x;
    else if (!strcmp(name, "--latency-window")) {
      if (x < 3 || x > LATENCY_WINDOW_MAX || x != floor(x)) return usage(why);
      opt.core.latency_window = (int)x;
    } else if (!strcmp(name, "--latency-change-run")) {
      if (x != floor(x) || x > LATENCY_WINDOW_MAX) return usage(why);
      opt.core.latency_change_run = (int)x;
    } else if (!strcmp(name, "--latency-threshold")) {
      if (!(x > 0)) return usage(why);
      opt.core.latency_threshold = x;
    } else if (!strcmp(name, "--stale-periods")) {
      if (x < 1 || x != floor(x)) return usage(why);
      opt.core.stale_periods = (int)x;
    } else if (!strcmp(name, "--heartbeat-timeout")) {
      if (!(x > 0)) return usage(why);
      opt.core.heartbeat_timeout = x;
    } else {
      snprintf(why, sizeof(why), "unknown option %s", name);
      return usage(why);
    }
  }
  if (!opt.channel == !opt.remote) return usage("give one bus: --channel IFNAME (SocketCAN) or --remote HOST:PORT");
  if (rt.required && !realtime_possible()) {
    fprintf(stderr, "rhc-controller: error: --realtime=require: " NOT_PRIVILEGED "\n");
    return 2;
  }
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
    filters[n].id = ((uint32_t)opt.core.node << 5) | (uint32_t)cmd;
    filters[n].mask = 0x7FFu & ~(uint32_t)(size - 1);
    ++n;
    cmd += size;
  }
  return n;
}

int main(int argc, char **argv) {
  const int parsed = parse(argc, argv);
  if (parsed) return parsed;
  const int trajectory = !strcmp(opt.trajectory, "eight") ? RHC_EIGHT : !strcmp(opt.trajectory, "circle") ? RHC_CIRCLE
                                                                                                        : RHC_LINE;
  if (rhc_core_init_law(trajectory, opt.offset_x, opt.offset_y, opt.core.ts) != RHC_OK)
    return usage("the compiled parameters are invalid");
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
  FILE *log = open_log();
  rhc_core_init(&core, &opt.core, (rhc_core_io){send_on_link, stopwatch, NULL}, log);
  const int code = serve() < 0 ? 2 : 0;
  if (log) fclose(log);
  write_summary();
  can_link_close(&link_);
  fflush(stdout);
  return code;
}
