/*
 * replay: run the C step on recorded problems and check it against the recorded outputs.
 *
 *   replay FILE [--tolerance TOL] [--passes N]
 *
 * FILE holds a run's configuration and, per step, the inputs of the step and the outputs
 * the Python controller gave (written by `rhc-hil codegen --record`). The first pass checks
 * every step: the command and the plan within TOL (default 1e-6), and the same solver
 * status. Each further pass runs the same steps again from rhc_init, for timing only. It
 * prints one JSON line; the exit status is 0 if every step agreed, 1 if not, 2 on bad input.
 */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "rhc_step.h"

#define MAGIC "RHCREC01"
#define CONFIG_FIELDS 14
#define INPUT_FIELDS 15  /* reset, t, pose[3], pose_age, delay, hidden, known_from, before[2], prev[2], n_moves, pad */
#define OUTPUT_FIELDS 3  /* status, fallback, n_plan; then the plan */

typedef struct {
  int horizon;
  int steps;
  int max_moves;
  long record_doubles;
  double *records;
  rhc_move *moves;
  rhc_config config;
} recording;

static int fail_input(const char *path, const char *why) {
  fprintf(stderr, "replay: error: %s: %s\n", path, why);
  return 2;
}

static int read_recording(const char *path, recording *rec) {
  FILE *file = fopen(path, "rb");
  if (!file) return fail_input(path, strerror(errno));
  char magic[8];
  int header[4];
  double config[CONFIG_FIELDS];
  if (fread(magic, 1, 8, file) != 8 || memcmp(magic, MAGIC, 8) != 0 || fread(header, sizeof(int), 4, file) != 4 ||
      fread(config, sizeof(double), CONFIG_FIELDS, file) != CONFIG_FIELDS) {
    fclose(file);
    return fail_input(path, "not a recording of this format (" MAGIC ")");
  }
  rec->horizon = header[0];
  rec->steps = header[1];
  rec->max_moves = header[2];
  if (rec->horizon != RHC_H) {
    fclose(file);
    fprintf(stderr, "replay: error: %s: recorded at h = %d, this step was generated for h = %d\n", path,
            rec->horizon, RHC_H);
    return 2;
  }
  if (rec->steps <= 0 || rec->max_moves < 0) {
    fclose(file);
    return fail_input(path, "no steps recorded");
  }
  rhc_config *c = &rec->config;
  c->trajectory = (int)config[0];
  c->reverse = (int)config[1];
  c->line_vx = config[2];
  c->line_vy = config[3];
  c->offset_x = config[4];
  c->offset_y = config[5];
  c->sample_time_s = config[6];
  c->v_max = config[7];
  c->w_max = config[8];
  c->wheel_v_max = config[9];
  c->accel_max = config[10];
  c->ang_accel_max = config[11];
  c->track_width = config[12];
  c->filter_ratio = config[13];
  rec->record_doubles = INPUT_FIELDS + 3L * rec->max_moves + OUTPUT_FIELDS + 2L * RHC_NU;
  const size_t count = (size_t)rec->record_doubles * (size_t)rec->steps;
  rec->records = malloc(count * sizeof(double));
  rec->moves = malloc(((size_t)rec->max_moves + 1) * sizeof(rhc_move));
  if (!rec->records || !rec->moves) {
    fclose(file);
    return fail_input(path, "out of memory");
  }
  const size_t got = fread(rec->records, sizeof(double), count, file);
  fclose(file);
  if (got != count) return fail_input(path, "truncated");
  return 0;
}

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int compare_doubles(const void *a, const void *b) {
  const double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

/* One step's inputs from its record. */
static void load_input(const recording *rec, const double *r, rhc_input *in) {
  in->t_s = r[1];
  in->pose[0] = r[2];
  in->pose[1] = r[3];
  in->pose[2] = r[4];
  in->pose_age_s = r[5];
  in->delay_s = r[6];
  in->hidden_delay_s = r[7];
  in->known_from_s = r[8];
  in->before_v = r[9];
  in->before_w = r[10];
  in->prev_v = r[11];
  in->prev_w = r[12];
  in->n_moves = (int)r[13];
  const double *m = r + INPUT_FIELDS;
  for (int i = 0; i < in->n_moves; ++i) {
    rec->moves[i].at_s = m[3 * i];
    rec->moves[i].v = m[3 * i + 1];
    rec->moves[i].w = m[3 * i + 2];
  }
  in->moves = rec->moves;
}

int main(int argc, char **argv) {
  const char *path = NULL;
  double tolerance = 1e-6;
  long passes = 1;
  for (int i = 1; i < argc; ++i) {
    if (strcmp(argv[i], "--tolerance") == 0 && i + 1 < argc) {
      tolerance = strtod(argv[++i], NULL);
    } else if (strcmp(argv[i], "--passes") == 0 && i + 1 < argc) {
      passes = strtol(argv[++i], NULL, 10);
    } else if (argv[i][0] == '-' || path) {
      fprintf(stderr, "replay: error: usage: replay FILE [--tolerance TOL] [--passes N]\n");
      return 2;
    } else {
      path = argv[i];
    }
  }
  if (!path || !(tolerance > 0.0) || passes < 1) {
    fprintf(stderr, "replay: error: usage: replay FILE [--tolerance TOL > 0] [--passes N >= 1]\n");
    return 2;
  }
  recording rec;
  const int status = read_recording(path, &rec);
  if (status) return status;
  if (rhc_init(&rec.config) != RHC_OK) {
    fprintf(stderr, "replay: error: %s: the recorded configuration is invalid\n", path);
    return 2;
  }
  const long total = passes * (long)rec.steps;
  double *step_s = malloc((size_t)total * sizeof(double));
  if (!step_s) return fail_input(path, "out of memory");
  double worst_diff = 0.0;
  long mismatched_status = 0, disagreeing = 0, first_bad = -1;
  long n = 0;
  for (long pass = 0; pass < passes; ++pass) {
    if (pass > 0) rhc_init(&rec.config);
    for (int k = 0; k < rec.steps; ++k) {
      const double *r = rec.records + (size_t)k * (size_t)rec.record_doubles;
      rhc_input in;
      rhc_output out;
      load_input(&rec, r, &in);
      if (r[0] != 0.0) rhc_reset();
      const double began = now_s();
      rhc_step(&in, &out);
      step_s[n++] = now_s() - began;
      if (pass > 0) continue;
      const double *expected = r + INPUT_FIELDS + 3L * rec.max_moves;
      const int n_plan = (int)expected[2];
      double diff = 0.0;
      if (out.n_plan != n_plan) diff = INFINITY;
      for (int i = 0; i < n_plan && i < out.n_plan; ++i)
        for (int j = 0; j < 2; ++j) {
          const double d = fabs(out.plan[i][j] - expected[OUTPUT_FIELDS + 2 * i + j]);
          if (!(d <= diff)) diff = d;
        }
      const int same_status = out.status == (int)expected[0] && out.fallback == (int)expected[1];
      mismatched_status += !same_status;
      if (!(diff <= worst_diff)) worst_diff = diff;
      if (!same_status || !(diff <= tolerance)) {
        ++disagreeing;
        if (first_bad < 0) first_bad = k;
      }
    }
  }
  qsort(step_s, (size_t)n, sizeof(double), compare_doubles);
  printf("{\"steps\": %d, \"passes\": %ld, \"tolerance\": %g, \"max_abs_diff\": %.3e, \"status_mismatches\": %ld, "
         "\"disagreeing_steps\": %ld, \"first_disagreeing_step\": %ld, \"timed_steps\": %ld, "
         "\"step_us_p50\": %.3f, \"step_us_p99\": %.3f, \"step_us_max\": %.3f, \"agree\": %s}\n",
         rec.steps, passes, tolerance, worst_diff, mismatched_status, disagreeing, first_bad, n,
         1e6 * step_s[n / 2], 1e6 * step_s[(long)(0.99 * (double)(n - 1))], 1e6 * step_s[n - 1],
         disagreeing == 0 ? "true" : "false");
  free(step_s);
  free(rec.records);
  free(rec.moves);
  return disagreeing == 0 ? 0 : 1;
}
