/*
 * The rhc-hil frames on the C side: AUTOSAR E2E Profile 1 (CRC-8 SAE J1850 over the data id,
 * the frame's own 11-bit id, low byte then high, and payload bytes 1..7; a 4-bit counter
 * 0..14 in byte 1), the counter rules of the receiver, and the wrapped 0.1 ms time stamps.
 * The payloads themselves are packed and unpacked by the code cantools generates from
 * bus/rhc.dbc (rhc_dbc.h).
 */
#ifndef RHC_PROTOCOL_H
#define RHC_PROTOCOL_H

#include <stdint.h>

#include "rhc_constants.h" /* the counter rules and the time stamps' resolution, from the DBC and bus/protocol.py */

/* the message numbers (id & 0x1F) of bus/rhc.dbc */
enum rhc_cmd {
  RHC_AUTH_OPERATOR = 0, RHC_AUTH_CONTROLLER = 1, RHC_AUTH_FIRMWARE = 2, RHC_ESTOP = 3, RHC_ESTOP_CLEAR = 4,
  RHC_RESUME = 5, RHC_HEARTBEAT = 6, RHC_WHEEL_STATE = 9, RHC_ENCODER = 10,
  RHC_POSE = 11, RHC_POSE_TIME = 12, RHC_WHEEL_CMD = 13, RHC_CMD_TIMING = 14, RHC_TORQUES = 15,
  RHC_CLOCK_SYNC = 16, RHC_CLOCK_ECHO = 17, RHC_POSE_SAMPLE = 18, RHC_CLEAR_ERRORS = 24, RHC_FV_SYNC = 26
};

/* why a frame was refused: the same names as the Python decoder's counts */
enum rhc_refusal {
  RHC_TAKEN = 0, RHC_UNKNOWN_ID, RHC_DLC, RHC_CRC, RHC_BAD_COUNTER, RHC_REPEATED, RHC_WRONG_SEQUENCE,
  RHC_DECODE, RHC_REFUSALS
};
extern const char *const rhc_refusal_names[RHC_REFUSALS];

typedef struct {
  int known;
  int last;
  int candidate;
  int run;
} rhc_counter_state;

/* The Profile 1 CRC of an 8-byte frame with the given id. */
uint8_t rhc_e2e_crc(uint32_t id, const uint8_t data[8]);

/* Write counter and CRC into bytes 0 and 1 of `data` (the counter in the low nibble of byte 1). */
void rhc_e2e_protect(uint32_t id, uint8_t data[8], int counter);

/* The counter rules for a frame whose CRC passed: RHC_TAKEN (and *lost, *late), or why not.
   `self_ordered`: a plan move or a timing report, whose payload orders it, is late behind
   the newest and never out of sequence. The state moves only for a frame taken, not late. */
int rhc_e2e_sequence(rhc_counter_state *state, int counter, int self_ordered, int *lost, int *late);

/* A monotonic time as the frames carry it: its count of 0.1 ms modulo 2^16. */
uint16_t rhc_stamp(double t_s);

/* The time whose wrapped stamp (in s) is `stamp_s`, nearest to `near_s`. */
double rhc_unwrap(double stamp_s, double near_s);

/* later - earlier, either a wrapped stamp, on one clock; never negative. */
double rhc_clock_difference(double later_s, double earlier_s);

#endif /* RHC_PROTOCOL_H */
