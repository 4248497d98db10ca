/*
 * A classic CAN link for the C controller: SocketCAN (a raw CAN socket on an interface
 * such as vcan0), or the loopback bus server of rhc-hil (python-can's `remote` protocol,
 * binary frames over a WebSocket), for hosts whose kernel has no CAN.
 */
#ifndef CAN_LINK_H
#define CAN_LINK_H

#include <stddef.h>
#include <stdint.h>

#define CAN_LINK_FILTERS_MAX 32
#define CAN_LINK_RX_BYTES 65536

typedef struct {
  uint32_t id;
  uint32_t mask;
} can_link_filter;

typedef struct {
  int fd;
  int remote;                     /* 0: SocketCAN, 1: the bus server */
  unsigned char rx[CAN_LINK_RX_BYTES];
  size_t rx_len;
  unsigned long sent;
  unsigned long send_failures;
} can_link;

/* Open a raw CAN socket on `interface`, passing only the frames the filters let through.
   Returns 0, or -1 with a one-line reason in `error`. */
int can_link_open_socketcan(can_link *link, const char *interface, const can_link_filter *filters,
                            int n_filters, char *error, size_t error_size);

/* Connect to the bus server at host:port (127.0.0.1 by default in rhc-hil) and ask for the
   frames the filters let through. Returns 0, or -1 with a one-line reason. */
int can_link_open_remote(can_link *link, const char *host, int port, const can_link_filter *filters,
                         int n_filters, char *error, size_t error_size);

/* Send one classic data frame (standard id, 0-8 bytes). Returns 0, or -1 (counted). */
int can_link_send(can_link *link, uint32_t id, const uint8_t *data, int length);

/* Read one frame if one is waiting: 1 and the frame, 0 if none, -1 if the link is gone.
   Error and remote frames, extended ids and FD frames come back with length -1. */
int can_link_receive(can_link *link, uint32_t *id, uint8_t data[8], int *length);

/* Wait up to timeout_s for something to read. Returns >0 if readable, 0 on timeout. */
int can_link_wait(can_link *link, double timeout_s);

void can_link_close(can_link *link);

#endif /* CAN_LINK_H */
