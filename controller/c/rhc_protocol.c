/* E2E Profile 1, counters and time stamps: see rhc_protocol.h. */
#include "rhc_protocol.h"

#include <math.h>

const char *const rhc_refusal_names[RHC_REFUSALS] = {"taken", "unknown_id", "dlc", "crc", "bad_counter",
                                                     "repeated", "wrong_sequence", "decode"};

static uint8_t crc8_update(uint8_t crc, uint8_t byte) {
  crc ^= byte;
  for (int bit = 0; bit < 8; ++bit) crc = (uint8_t)((crc & 0x80) ? (crc << 1) ^ 0x1D : crc << 1);
  return crc;
}

uint8_t rhc_e2e_crc(uint32_t id, const uint8_t data[8]) {
  uint8_t crc = crc8_update(0x00, (uint8_t)(id & 0xFF));
  crc = crc8_update(crc, (uint8_t)(id >> 8));
  for (int i = 1; i < 8; ++i) crc = crc8_update(crc, data[i]);
  return crc;
}

void rhc_e2e_protect(uint32_t id, uint8_t data[8], int counter) {
  data[1] = (uint8_t)((data[1] & 0xF0) | (counter & 0x0F));
  data[0] = rhc_e2e_crc(id, data);
}

static int mod15(int value) { return ((value % RHC_COUNTER_MODULO) + RHC_COUNTER_MODULO) % RHC_COUNTER_MODULO; }

int rhc_e2e_sequence(rhc_counter_state *state, int counter, int self_ordered, int *lost, int *late) {
  *lost = 0;
  *late = 0;
  if (state->known) {
    const int delta = mod15(counter - state->last);
    if (delta == 0) return RHC_REPEATED;
    if (delta > RHC_MAX_COUNTER_DELTA) {
      if (self_ordered) {
        *late = RHC_COUNTER_MODULO - delta <= RHC_LATE_WINDOW;
      } else {  /* a break: RHC_RESYNC_RUN frames in order with each other resynchronise */
        if (state->run > 0 && mod15(counter - state->candidate) == 1) ++state->run;
        else state->run = 1;
        state->candidate = counter;
        if (state->run < RHC_RESYNC_RUN) return RHC_WRONG_SEQUENCE;
      }
    } else {
      *lost = delta - 1;
    }
  }
  if (!*late) {
    state->known = 1;
    state->last = counter;
    state->run = 0;
  }
  return RHC_TAKEN;
}

uint16_t rhc_stamp(double t_s) {
  const long long count = llround(t_s / RHC_TIME_LSB_S);
  return (uint16_t)(((count % RHC_TIME_STEPS) + RHC_TIME_STEPS) % RHC_TIME_STEPS);
}

static double signed_wrapped(double difference) {
  double r = fmod(difference + RHC_TIME_WRAP_S / 2, RHC_TIME_WRAP_S);
  if (r < 0) r += RHC_TIME_WRAP_S;
  return r - RHC_TIME_WRAP_S / 2;
}

double rhc_unwrap(double stamp_s, double near_s) {
  double phase = fmod(near_s, RHC_TIME_WRAP_S);
  if (phase < 0) phase += RHC_TIME_WRAP_S;
  return near_s + signed_wrapped(stamp_s - phase);
}

double rhc_clock_difference(double later_s, double earlier_s) {
  const double d = signed_wrapped(later_s - earlier_s);
  return d > 0.0 ? d : 0.0;
}
