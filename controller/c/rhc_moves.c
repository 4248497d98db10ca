#include "rhc_moves.h"

#include "rhc_dbc.h"
#include "rhc_protocol.h"

static double clamp(double value, double low, double high) { return value < low ? low : value > high ? high : value; }

uint16_t rhc_wheel_cmd_payload(uint8_t data[8], int plan, int remaining, double left, double right, double act_at_s) {
  struct rhc_dbc_wheel_cmd_t msg;
  rhc_dbc_wheel_cmd_init(&msg);
  msg.plan = (uint8_t)plan;
  msg.remaining = (uint8_t)remaining;
  msg.left_speed = rhc_dbc_wheel_cmd_left_speed_encode(clamp(left, -20.48, 20.4775));
  msg.right_speed = rhc_dbc_wheel_cmd_right_speed_encode(clamp(right, -20.48, 20.4775));
  msg.act_at = rhc_stamp(act_at_s);
  rhc_dbc_wheel_cmd_pack(data, &msg, 8);
  return msg.act_at;
}
