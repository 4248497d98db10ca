/*
 * The RHC step on a timeline it keeps: what controller/compiled.py and rhc-controller call.
 * Before the step it forgets the moves no replay of this step needs: those superseded more
 * than tl->retain_s before the earlier of this step's start and the last one's (a later pose
 * may be older than this one). Then it hands the rest to rhc_step.
 */
#ifndef TIMELINE_STEP_H
#define TIMELINE_STEP_H

#include "rhc_step.h"
#include "timeline.h"

/* rhc_step with in's moves, before_v/w and known_from_s taken from tl. Returns rhc_step's code. */
int timeline_step(timeline *tl, rhc_input *in, rhc_output *out);

#endif /* TIMELINE_STEP_H */
