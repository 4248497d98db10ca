/*
 * The actuation latency estimate for the C controller (controller/latency.py): the median of
 * a window of samples, restarted when the latency steps, with its upper spread.
 */
#ifndef LATENCY_H
#define LATENCY_H

#define LATENCY_WINDOW_MAX 256
#define LATENCY_MIN_SAMPLES 3

typedef struct {
  double samples[LATENCY_WINDOW_MAX]; /* oldest first */
  int n;
  int window;
  double threshold_s;
  int change_run;
  int learnt;
  double measured_s;
  double spread_s;
} latency_estimate;

void latency_init(latency_estimate *e, int window, double threshold_s, int change_run);

/* One measured latency (send -> the frame reached the drive). */
void latency_add(latency_estimate *e, double sample_s);

/* Re-estimate. Returns 1 and the latency to plan for in *planned_s if it drifted from
   in_use_s by more than the threshold, else 0. */
int latency_update(latency_estimate *e, double in_use_s, double *planned_s);

#endif /* LATENCY_H */
