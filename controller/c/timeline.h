/*
 * The moves that act on the robot, for the C controller: each move with the instant it acts
 * from and the instant it was planned for, and whether the drive reported it, in time order
 * (controller/predictor.py's CommandHistory).
 */
#ifndef TIMELINE_H
#define TIMELINE_H

#include "rhc_step.h"

#define TIMELINE_MAX 4096

typedef struct {
  rhc_move moves[TIMELINE_MAX];   /* at_s: when it acts (retimed to the drive's report) */
  double planned_s[TIMELINE_MAX]; /* when it was planned to act */
  unsigned char reported[TIMELINE_MAX]; /* the drive reported that it acted */
  int n;
  double before_v, before_w;      /* what acts before the first move */
  double known_from_s;            /* before this instant what acted is not known */
  int reports_expected;           /* a move recorded waits for the drive's report (else it is taken as acted) */
  double retain_s;                /* how long after it was superseded timeline_step keeps a move */
  double replayed_from_s;         /* the instant the last step's replays started from */
} timeline;

/* An empty timeline, at rest, whose moves wait for the drive's reports. */
void timeline_init(timeline *tl);

/* A move acting from act_at_s: it supersedes every move timed at or after it. */
void timeline_record(timeline *tl, double act_at_s, double v, double w);

/* The move planned for planned_s acted at actual_s. Returns 1, or 0 if it is not here. The
   unreported moves just before it that the drive dropped (slivers before it, or moves it
   followed within 5 ms of their instant) act from actual_s too, that is for no time. */
int timeline_retime(timeline *tl, double planned_s, double actual_s);

/* Forget every move: what acted before the next one recorded is taken to be at rest, and
   not known for sure. */
void timeline_clear(timeline *tl);

/* Forget the moves superseded before t_s. */
void timeline_forget_before(timeline *tl, double t_s);

/* The moves of a plan after its first: plan[j] acts from first_at_s + j * ts_s, j = 1 .. n - 1. */
void timeline_record_plan(timeline *tl, double first_at_s, double ts_s, const double plan[][2], int n);

#endif /* TIMELINE_H */
