/* The latency estimate: see latency.h. */
#include "latency.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

static int compare(const void *a, const void *b) {
  const double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

/* the median as Python's statistics.median takes it: the mean of the middle two of an even count */
static double median(const double *values, int n) {
  double sorted[LATENCY_WINDOW_MAX];
  memcpy(sorted, values, sizeof(double) * (size_t)n);
  qsort(sorted, (size_t)n, sizeof(double), compare);
  return n % 2 ? sorted[n / 2] : 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]);
}

static int all_beyond(const double *values, int n, double centre, double margin) {
  int above = 1, below = 1;
  for (int i = 0; i < n; ++i) {
    above &= values[i] > centre + margin;
    below &= values[i] < centre - margin;
  }
  return above || below;
}

void latency_init(latency_estimate *e, int window, double threshold_s, int change_run) {
  memset(e, 0, sizeof(*e));
  e->window = window < LATENCY_WINDOW_MAX ? window : LATENCY_WINDOW_MAX;
  e->threshold_s = threshold_s;
  e->change_run = change_run;
}

void latency_add(latency_estimate *e, double sample_s) {
  if (e->n == e->window) {
    memmove(e->samples, e->samples + 1, sizeof(double) * (size_t)(e->n - 1));
    --e->n;
  }
  e->samples[e->n++] = sample_s;
}

/* The robust estimate: the median, unless the newest change_run samples all sit on one side of
   it by more than the threshold and 4 median absolute deviations; then the window restarts
   from them. */
static double robust(latency_estimate *e) {
  const double estimate = median(e->samples, e->n);
  const int run = e->change_run;
  if (!run || e->n <= run) return estimate;
  const double *newest = e->samples + e->n - run;
  if (!all_beyond(newest, run, estimate, e->threshold_s)) return estimate;
  double deviations[LATENCY_WINDOW_MAX];
  for (int i = 0; i < e->n; ++i) deviations[i] = fabs(e->samples[i] - estimate);
  const double spread = median(deviations, e->n);
  if (!all_beyond(newest, run, estimate, fmax(e->threshold_s, 4 * spread))) return estimate;
  memmove(e->samples, newest, sizeof(double) * (size_t)run);
  e->n = run;
  return median(e->samples, e->n);
}

int latency_update(latency_estimate *e, double in_use_s, double *planned_s) {
  if (e->n < LATENCY_MIN_SAMPLES) return 0;
  e->measured_s = robust(e);
  double sorted[LATENCY_WINDOW_MAX];
  memcpy(sorted, e->samples, sizeof(double) * (size_t)e->n);
  qsort(sorted, (size_t)e->n, sizeof(double), compare);
  const int at = (int)(0.9 * e->n) < e->n - 1 ? (int)(0.9 * e->n) : e->n - 1;
  e->spread_s = fmax(0.0, sorted[at] - e->measured_s);
  e->learnt = 1;
  *planned_s = e->measured_s + e->spread_s;
  return fabs(*planned_s - in_use_s) > e->threshold_s;
}
