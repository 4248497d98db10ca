/*
 * A plan move as a WheelCmd payload (bus/rhc.dbc), packed by the code cantools generates
 * (rhc_dbc.h); the E2E counter and CRC are the sender's (rhc_e2e_protect).
 */
#ifndef RHC_MOVES_H
#define RHC_MOVES_H

#include <stdint.h>

/* Pack move `remaining` (moves after it) of plan `plan`: wheel speeds in rad/s, clamped to the
   DBC's range, acting at the monotonic instant `act_at_s`. Returns the ActAt stamp it carries. */
uint16_t rhc_wheel_cmd_payload(uint8_t data[8], int plan, int remaining, double left, double right, double act_at_s);

#endif /* RHC_MOVES_H */
