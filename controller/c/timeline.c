/* The timeline of moves: see timeline.h. */
#include "timeline.h"

#include <math.h>
#include <string.h>

#define RETIME_TOL_S 1.5e-4 /* a report names its move by its instant, to the frames' 0.1 ms */
#define SLIVER_S 1e-3       /* a move planned less than this before the next one is a sliver */
/* A move not reported, whose successor acted within this of its instant, was dropped by the
   drive (the successor's plan began before the drive's next tick). */
#define DROPPED_WITHIN_S 5e-3

void timeline_init(timeline *tl) {
  tl->n = 0;
  tl->before_v = tl->before_w = 0.0;
  tl->known_from_s = -INFINITY;
  tl->reports_expected = 1;
  tl->retain_s = 0.0;
  tl->replayed_from_s = -INFINITY;
}

void timeline_record(timeline *tl, double act_at_s, double v, double w) {
  while (tl->n > 0 && tl->moves[tl->n - 1].at_s >= act_at_s) --tl->n;
  if (tl->n == TIMELINE_MAX) timeline_forget_before(tl, INFINITY);  /* full: keep the newest only */
  tl->moves[tl->n].at_s = act_at_s;
  tl->moves[tl->n].v = v;
  tl->moves[tl->n].w = w;
  tl->planned_s[tl->n] = act_at_s;
  tl->reported[tl->n] = (unsigned char)!tl->reports_expected;
  ++tl->n;
  if (tl->known_from_s == INFINITY) tl->known_from_s = act_at_s;
}

int timeline_retime(timeline *tl, double planned_s, double actual_s) {
  for (int i = tl->n - 1; i >= 0; --i) {
    if (fabs(tl->planned_s[i] - planned_s) <= RETIME_TOL_S) {
      tl->moves[i].at_s = actual_s;
      tl->reported[i] = 1;
      /* the unreported moves just before it that the drive dropped act for no time */
      for (int j = i - 1; j >= 0 && !tl->reported[j]; --j) {
        if (tl->planned_s[j] < planned_s - SLIVER_S && tl->planned_s[j] < actual_s - DROPPED_WITHIN_S) break;
        if (tl->moves[j].at_s < actual_s) tl->moves[j].at_s = actual_s;
      }
      return 1;
    }
    if (tl->planned_s[i] < planned_s - RETIME_TOL_S) return 0;
  }
  return 0;
}

void timeline_clear(timeline *tl) {
  tl->n = 0;
  tl->before_v = tl->before_w = 0.0;
  tl->known_from_s = INFINITY;
}

void timeline_forget_before(timeline *tl, double t_s) {
  int drop = 0;
  while (tl->n - drop >= 2 && tl->moves[drop + 1].at_s <= t_s) ++drop;
  if (drop == 0) return;
  tl->before_v = tl->moves[drop - 1].v;
  tl->before_w = tl->moves[drop - 1].w;
  memmove(tl->moves, tl->moves + drop, sizeof(rhc_move) * (size_t)(tl->n - drop));
  memmove(tl->planned_s, tl->planned_s + drop, sizeof(double) * (size_t)(tl->n - drop));
  memmove(tl->reported, tl->reported + drop, (size_t)(tl->n - drop));
  tl->n -= drop;
}

void timeline_record_plan(timeline *tl, double first_at_s, double ts_s, const double plan[][2], int n) {
  for (int j = 1; j < n; ++j) timeline_record(tl, first_at_s + j * ts_s, plan[j][0], plan[j][1]);
}
