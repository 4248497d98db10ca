/*
 * The C controller's loop core (controller/process.py's ControllerProcess.step): time
 * passed in, frames handed in and out, no clock, no sleep and no socket of its own.
 *
 *   rhc_core_frame(core, id, data, length, now)  each frame read from the bus, at its instant
 *   next = rhc_core_step(core, now)               whatever the phase asks for at `now`; the
 *                                                 instant it is next due (NAN once it is over)
 *
 * The process (rhc_controller.c) reads the bus until the core is due and calls it, as
 * CANopenNode's CO_process is called with the time passed and hands back when it is next due.
 * Its frames go out through io.send, which says when each one went; its step is timed by
 * io.stopwatch. The law's own state (rhc_step.c, the timeline) is static, one per process.
 */
#ifndef CONTROLLER_CORE_H
#define CONTROLLER_CORE_H

#include <stdint.h>
#include <stdio.h>

#include "latency.h"
#include "rhc_constants.h"
#include "rhc_protocol.h"
#include "rhc_step.h"
#include "timeline.h"

#define RHC_SAMPLES_MAX 20000
#define RHC_SENT_MAX 8192 /* moves remembered to match the drive's reports */

enum rhc_phase { RHC_PHASE_FIRMWARE, RHC_PHASE_LEARNING, RHC_PHASE_DRIVING, RHC_PHASE_ENDED, RHC_PHASE_FAILED };
enum rhc_drive_state { RHC_STATE_BOOT, RHC_STATE_READY, RHC_STATE_RUNNING, RHC_STATE_FAULT, RHC_STATE_ESTOP, RHC_STATE_HELD };
extern const char *const rhc_state_names[6];

typedef struct {
  int node;
  double ts;
  double duration;          /* s of reference time; 0: until stopped */
  double initial_delay;
  double plan_lead;
  int latency_window;
  int latency_change_run;
  double latency_threshold;
  int stale_periods;
  double heartbeat_timeout;
} rhc_core_options;

typedef struct {
  /* send one 8-byte frame; 0 and the instant it went out in *sent_at, or -1 */
  int (*send)(void *context, uint32_t id, const uint8_t data[8], double *sent_at);
  double (*stopwatch)(void *context); /* s, for the step's own time */
  void *context;
} rhc_core_io;

typedef struct {
  double values[RHC_SAMPLES_MAX];
  long count;
  int n;
} rhc_samples;

typedef struct {
  uint16_t stamp;
  int plan;
  double sent_s;
  double planned_s;
  int used;
} rhc_sent_move;

typedef struct {
  rhc_core_options opt;
  rhc_core_io io;
  FILE *log;                /* log.csv's rows (NULL: none) */
  int phase;
  char error[256];          /* why, in RHC_PHASE_FAILED */
  timeline tl;
  latency_estimate latency;
  rhc_output step_out;
  rhc_sent_move sent[RHC_SENT_MAX];
  int sent_next;
  unsigned long moves_sent, learning_moves_from; /* every move that went out; as learning began */
  int send_counter[32];
  rhc_counter_state receive_counter[32];
  unsigned long frames_sent[32], frames_received[32], refused[RHC_REFUSALS], send_failures;
  unsigned long frames_lost, frames_late, unmatched_reports, moves_retimed, unpaired_poses;
  rhc_samples st_latency, st_lateness, st_step, st_pose_age, st_period;
  /* the feedback */
  int fw_state, fw_resyncs, fw_faults, fw_latch;
  int found_stopped;        /* -1 until the first heartbeat; then whether the drive was away from its start */
  int have_pose, pending_pose, pending_counter;
  double pose[3], pending[3], pose_sampled, pose_received, pending_received;
  /* the loop's own */
  double delay_s, start_s;
  int plan_number, delay_updates, solver_failures, capped_solves, periods, overruns, stale_count, held_periods;
  double capped_last_t_s;   /* the time of the last solve capped at max_iter */
  int fault_clears, episode, resyncs_handled;
  double clear_due, prev_v, prev_w;
  double waiting_since, learnt_at, learning_from, learning_deadline, loop_ended;
  double driving_began, end_s, previous_tick, held_since, last_flush, reference_t;
  double reference_paused_s; /* how long the reference clock stood still while the robot was held */
  long k;                   /* the period due next */
} rhc_core;

/* The law (rhc_step.c) for `trajectory` (enum rhc_trajectory) moved by the offset, at period ts,
   with the compiled parameters (rhc_params.h): rhc_init's code. */
int rhc_core_init_law(int trajectory, double offset_x, double offset_y, double ts);

/* Set the core up to wait for the drive (the law set up first, rhc_core_init_law). */
void rhc_core_init(rhc_core *core, const rhc_core_options *opt, rhc_core_io io, FILE *log);

/* One frame read at `now`: checked (E2E, counters) and taken into the feedback. `length` < 0: an id
   nobody should send. */
void rhc_core_frame(rhc_core *core, uint32_t id, const uint8_t *data, int length, double now);

/* The phase's work at `now`: the instant the core is next due, or NAN once it ended or failed. */
double rhc_core_step(rhc_core *core, double now);

/* Stop where it is (a signal): a driving core leaves the wheels still, with a still plan. */
void rhc_core_stop(rhc_core *core, double now);

/* The q-th percentile with linear interpolation (numpy's default), NAN when empty. */
double rhc_percentile(const rhc_samples *s, double q);

#endif /* CONTROLLER_CORE_H */
