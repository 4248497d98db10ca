/*
 * The control step of the robust receding-horizon controller, in C with static memory.
 *
 * One call does what the Python step does in the robust (default) and predictor modes:
 * it samples the reference, starts the prediction from the filtered pose (the robustness
 * filter), carries it through the moves on the timeline to the instant the new move acts,
 * fills the LTV prediction rows (Eqs. 39-41) of the generated OSQP problem, solves it, and
 * guards the command and the rest of the plan (Eqs. 51-53 and the acceleration limits).
 * Nothing is allocated: every buffer is static, sized by rhc_layout.h at generation.
 *
 * The hidden-delay estimate is not in here: the caller passes the delay it found.
 */
#ifndef RHC_STEP_H
#define RHC_STEP_H

#include "rhc_layout.h"

#ifdef __cplusplus
extern "C" {
#endif

enum rhc_trajectory { RHC_EIGHT = 0, RHC_CIRCLE = 1, RHC_LINE = 2 };
enum rhc_fallback { RHC_FALLBACK_NONE = 0, RHC_FALLBACK_PLAN = 1, RHC_FALLBACK_FEEDFORWARD = 2 };
enum { RHC_STATUS_SOLVED = 1 };  /* OSQP's status_val of a solved problem */
enum rhc_init_error { RHC_OK = 0, RHC_BAD_TRAJECTORY = 1, RHC_BAD_LIMIT = 2, RHC_BAD_SAMPLE_TIME = 3 };

/* What stays fixed for a run: the reference path, Ts, the limits and the filter ratio. */
typedef struct {
  int trajectory;        /* enum rhc_trajectory */
  int reverse;           /* 1: driven backwards (heading + pi, v < 0) */
  double line_vx;        /* m/s: the line's velocity (RHC_LINE only) */
  double line_vy;
  double offset_x;       /* m: the path moved by a constant (a fleet's robots) */
  double offset_y;
  double sample_time_s;  /* Ts */
  double v_max;          /* m/s, Eq. 54 */
  double w_max;          /* rad/s, Eq. 54 */
  double wheel_v_max;    /* m/s: r * wheel_speed_max, Eq. 51 */
  double accel_max;      /* m/s^2 */
  double ang_accel_max;  /* rad/s^2 */
  double track_width;    /* m: L */
  double filter_ratio;   /* the robustness filter's time constant / the delay (0: none) */
} rhc_config;

/* One move of the timeline: (v, w) acts from at_s until the next move. */
typedef struct {
  double at_s;
  double v;
  double w;
} rhc_move;

/* One step's inputs: time, the pose and its age, the delays and the timeline. */
typedef struct {
  double t_s;              /* the step's time on the reference clock */
  double pose[3];          /* measured (x, y, theta) */
  double pose_age_s;       /* how long before t_s the pose was measured */
  double delay_s;          /* D */
  double hidden_delay_s;   /* the hidden delay found by the caller (0: none) */
  double known_from_s;     /* before this instant the timeline does not know what acted */
  double before_v;         /* what acts before the first move */
  double before_w;
  const rhc_move *moves;   /* in time order */
  int n_moves;
  double prev_v;           /* the command sent last step */
  double prev_w;
} rhc_input;

/* One step's outputs. plan[0] is (v, w); plan[1 .. n_plan-1] the later moves, Ts apart. */
typedef struct {
  double v;
  double w;
  int n_plan;
  int status;              /* OSQP's status_val of this solve (1: solved) */
  int iterations;
  int fallback;            /* enum rhc_fallback */
  int guarded;             /* the last guard changed (v, w) */
  double error[3];         /* e(k) at the measurement instant (Eq. 12) */
  double ref_pose[3];      /* the reference pose at the measurement instant */
  double e_pred[3];        /* the predicted error the QP starts from */
  double plan[RHC_NU][2];
} rhc_output;

/* Set the run's constants and forget every state. Returns enum rhc_init_error. */
int rhc_init(const rhc_config *config);

/* Forget the filter, the last plan and the solver's warm start: the robot is at rest. */
void rhc_reset(void);

/* The time within window_s of around_s (and not before 0) at which the path passes nearest
   (x, y), to RHC_NEAREST_STEP_S: where a robot that stopped near its path rejoins it. */
#define RHC_NEAREST_STEP_S 1e-3
double rhc_nearest_time(double x, double y, double around_s, double window_s);

/* One control step. Returns 0, or -1 if rhc_init has not succeeded. */
int rhc_step(const rhc_input *input, rhc_output *output);

/* OSQP's text for the status of the last solve ("solved", "maximum iterations reached", ...). */
const char *rhc_status_text(void);

#ifdef __cplusplus
}
#endif

#endif /* RHC_STEP_H */
