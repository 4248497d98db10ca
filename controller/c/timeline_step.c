/* The step on a timeline: see timeline_step.h. */
#include "timeline_step.h"

int timeline_step(timeline *tl, rhc_input *in, rhc_output *out) {
  const double pose_age = in->pose_age_s > 0.0 ? in->pose_age_s : 0.0;
  if (!(in->delay_s == 0.0 && pose_age == 0.0)) {
    /* this step replays from its start; the filter, from the last step's start */
    const double starts_at = in->t_s - pose_age - in->hidden_delay_s;
    const double reach_from = starts_at < tl->replayed_from_s ? starts_at : tl->replayed_from_s;
    timeline_forget_before(tl, reach_from - tl->retain_s);
    tl->replayed_from_s = starts_at;
  }
  in->known_from_s = tl->known_from_s;
  in->before_v = tl->before_v;
  in->before_w = tl->before_w;
  in->moves = tl->moves;
  in->n_moves = tl->n;
  return rhc_step(in, out);
}
