/*
 * The C side's frames against known answers, with nothing of Python:
 * - AUTOSAR E2E Profile 1's example (data id 0x123, both id bytes, eight zero bytes): CRC 0xCC
 *   at counter 0, 0x91 at counter 1;
 * - a frozen WheelCmd frame as the Python Encoder builds it (tests/test_protocol.py holds the
 *   Python side to the same bytes): node 1, plan 5, move 3 before the last, 1.25 and -2.5
 *   rad/s, acting at 12.3456 s, counter 7.
 * Exit 0 when every frame matches; otherwise each mismatch on stderr, and exit 1.
 */
#include <stdio.h>
#include <string.h>

#include "rhc_moves.h"
#include "rhc_protocol.h"

static int failures = 0;

static void expect(const char *what, const uint8_t got[8], const uint8_t want[8]) {
  if (memcmp(got, want, 8) == 0) return;
  ++failures;
  fprintf(stderr, "protocol_check: %s:", what);
  for (int i = 0; i < 8; ++i) fprintf(stderr, " %02x", got[i]);
  fprintf(stderr, ", expected");
  for (int i = 0; i < 8; ++i) fprintf(stderr, " %02x", want[i]);
  fprintf(stderr, "\n");
}

int main(void) {
  uint8_t frame[8] = {0};
  rhc_e2e_protect(0x123, frame, 0);
  expect("E2E Profile 1 example, counter 0", frame, (const uint8_t[8]){0xcc, 0, 0, 0, 0, 0, 0, 0});
  memset(frame, 0, sizeof(frame));
  rhc_e2e_protect(0x123, frame, 1);
  expect("E2E Profile 1 example, counter 1", frame, (const uint8_t[8]){0x91, 0x01, 0, 0, 0, 0, 0, 0});
  rhc_wheel_cmd_payload(frame, 5, 3, 1.25, -2.5, 12.3456);
  rhc_e2e_protect((1u << 5) | RHC_WHEEL_CMD, frame, 7);
  expect("frozen WheelCmd", frame, (const uint8_t[8]){0x0a, 0x57, 0x43, 0x1f, 0x60, 0xf0, 0x40, 0xe2});
  if (failures == 0) printf("protocol_check: 3 frames as expected\n");
  return failures == 0 ? 0 : 1;
}
