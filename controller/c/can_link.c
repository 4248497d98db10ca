/* The CAN link: see can_link.h. */
#define _GNU_SOURCE
#include "can_link.h"

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <netdb.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#define OP_TEXT 0x1
#define OP_BINARY 0x2
#define OP_CLOSE 0x8
#define OP_PING 0x9
#define OP_PONG 0xA
#define BINARY_MESSAGE 1
#define FRAME_HEADER 15 /* type u8, timestamp f64, id u32, dlc u8, flags u8: big-endian */
#define FLAG_EXTENDED 0x1
#define FLAG_REMOTE 0x2
#define FLAG_ERROR 0x4
#define FLAG_FD 0x8

static void say(char *error, size_t size, const char *what, const char *detail) {
  snprintf(error, size, "%s: %s", what, detail);
}

int can_link_open_socketcan(can_link *link, const char *interface, const can_link_filter *filters,
                            int n_filters, char *error, size_t error_size) {
  memset(link, 0, sizeof(*link));
  link->fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
  if (link->fd < 0) {
    say(error, error_size, "no SocketCAN on this kernel (socket(PF_CAN))", strerror(errno));
    return -1;
  }
  struct can_filter kernel_filters[CAN_LINK_FILTERS_MAX];
  for (int i = 0; i < n_filters && i < CAN_LINK_FILTERS_MAX; ++i) {
    kernel_filters[i].can_id = filters[i].id;
    kernel_filters[i].can_mask = filters[i].mask | CAN_EFF_FLAG | CAN_RTR_FLAG;
  }
  if (n_filters > 0 && setsockopt(link->fd, SOL_CAN_RAW, CAN_RAW_FILTER, kernel_filters,
                                  (socklen_t)(sizeof(struct can_filter) * (size_t)n_filters)) < 0) {
    say(error, error_size, "cannot set the CAN filters", strerror(errno));
    close(link->fd);
    return -1;
  }
  struct ifreq ifr;
  memset(&ifr, 0, sizeof(ifr));
  snprintf(ifr.ifr_name, sizeof(ifr.ifr_name), "%s", interface);
  if (ioctl(link->fd, SIOCGIFINDEX, &ifr) < 0) {
    snprintf(error, error_size, "no CAN interface %s (bring it up with bus/vcan-up.sh)", interface);
    close(link->fd);
    return -1;
  }
  struct sockaddr_can address;
  memset(&address, 0, sizeof(address));
  address.can_family = AF_CAN;
  address.can_ifindex = ifr.ifr_ifindex;
  if (bind(link->fd, (struct sockaddr *)&address, sizeof(address)) < 0) {
    say(error, error_size, "cannot bind the CAN socket", strerror(errno));
    close(link->fd);
    return -1;
  }
  fcntl(link->fd, F_SETFL, fcntl(link->fd, F_GETFL) | O_NONBLOCK);
  return 0;
}

/* ---- the bus server's WebSocket ---------------------------------------------------- */

static int write_all(int fd, const unsigned char *data, size_t length) {
  while (length > 0) {
    const ssize_t n = send(fd, data, length, MSG_NOSIGNAL);
    if (n < 0) {
      if (errno == EINTR) continue;
      if (errno == EAGAIN || errno == EWOULDBLOCK) {
        struct pollfd p = {fd, POLLOUT, 0};
        poll(&p, 1, 20);
        continue;
      }
      return -1;
    }
    data += n;
    length -= (size_t)n;
  }
  return 0;
}

/* one masked client frame (RFC 6455: a client masks every frame) */
static int ws_send(int fd, int opcode, const unsigned char *payload, size_t length) {
  unsigned char frame[16 + 512];
  if (length > 512) return -1;
  size_t at = 0;
  frame[at++] = (unsigned char)(0x80 | opcode);
  if (length < 126) {
    frame[at++] = (unsigned char)(0x80 | length);
  } else {
    frame[at++] = 0x80 | 126;
    frame[at++] = (unsigned char)(length >> 8);
    frame[at++] = (unsigned char)(length & 0xFF);
  }
  const unsigned char mask[4] = {(unsigned char)rand(), (unsigned char)rand(), (unsigned char)rand(),
                                 (unsigned char)rand()};
  memcpy(frame + at, mask, 4);
  at += 4;
  for (size_t i = 0; i < length; ++i) frame[at + i] = payload[i] ^ mask[i % 4];
  return write_all(fd, frame, at + length);
}

static double wall_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_REALTIME, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* Read until `needle` is in the buffer or a timeout; the bytes read are left in link->rx. */
static int read_until(can_link *link, const char *needle, double timeout_s) {
  const double end = wall_s() + timeout_s;
  while (!memmem(link->rx, link->rx_len, needle, strlen(needle))) {
    const double left = end - wall_s();
    if (left <= 0 || link->rx_len >= sizeof(link->rx)) return -1;
    struct pollfd p = {link->fd, POLLIN, 0};
    if (poll(&p, 1, (int)(left * 1000) + 1) <= 0) continue;
    const ssize_t n = recv(link->fd, link->rx + link->rx_len, sizeof(link->rx) - link->rx_len, 0);
    if (n <= 0) return -1;
    link->rx_len += (size_t)n;
  }
  return 0;
}

/* The header of the server frame at the buffer's start: 1 and its payload's offset and size
   once the whole frame is in the buffer, else 0. */
static int ws_frame_bounds(const can_link *link, size_t *at, size_t *size) {
  if (link->rx_len < 2) return 0;
  const unsigned char *b = link->rx;
  *size = b[1] & 0x7F;
  *at = 2;
  if (*size == 126) {
    if (link->rx_len < 4) return 0;
    *size = ((size_t)b[2] << 8) | b[3];
    *at = 4;
  } else if (*size == 127) {
    if (link->rx_len < 10) return 0;
    *size = 0;
    for (int i = 0; i < 8; ++i) *size = (*size << 8) | b[2 + i];
    *at = 10;
  }
  return link->rx_len >= *at + *size;
}

/* One whole server frame from the buffer: its opcode and payload; 0 if not all here yet. */
static int ws_take(can_link *link, int *opcode, unsigned char *payload, size_t *length, size_t capacity) {
  size_t at, size;
  if (!ws_frame_bounds(link, &at, &size)) return 0;
  *opcode = link->rx[0] & 0x0F;
  *length = size < capacity ? size : capacity;
  memcpy(payload, link->rx + at, *length);
  memmove(link->rx, link->rx + at + size, link->rx_len - at - size);
  link->rx_len -= at + size;
  return 1;
}

int can_link_open_remote(can_link *link, const char *host, int port, const can_link_filter *filters,
                         int n_filters, char *error, size_t error_size) {
  memset(link, 0, sizeof(*link));
  link->remote = 1;
  struct addrinfo hints, *found = NULL;
  memset(&hints, 0, sizeof(hints));
  hints.ai_socktype = SOCK_STREAM;
  char service[16];
  snprintf(service, sizeof(service), "%d", port);
  if (getaddrinfo(host, service, &hints, &found) != 0 || !found) {
    snprintf(error, error_size, "cannot resolve bus server host %s", host);
    return -1;
  }
  link->fd = socket(found->ai_family, SOCK_STREAM, 0);
  if (link->fd < 0 || connect(link->fd, found->ai_addr, found->ai_addrlen) < 0) {
    snprintf(error, error_size, "no bus server at %s:%d: %s", host, port, strerror(errno));
    freeaddrinfo(found);
    if (link->fd >= 0) close(link->fd);
    return -1;
  }
  freeaddrinfo(found);
  const int one = 1;
  setsockopt(link->fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
  char request[512];
  const int n = snprintf(request, sizeof(request),
                         "GET /ws HTTP/1.1\r\nHost: %s:%d\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                         "Sec-WebSocket-Key: cmhjLWhpbC1jb250cm9sbGVy\r\nSec-WebSocket-Version: 13\r\n"
                         "Sec-WebSocket-Protocol: can.binary+json.v1\r\n\r\n", host, port);
  if (write_all(link->fd, (const unsigned char *)request, (size_t)n) < 0 || read_until(link, "\r\n\r\n", 5.0) < 0 ||
      strncmp((const char *)link->rx, "HTTP/1.1 101", 12) != 0) {
    snprintf(error, error_size, "the server at %s:%d is not a CAN bus server", host, port);
    close(link->fd);
    return -1;
  }
  const unsigned char *end = memmem(link->rx, link->rx_len, "\r\n\r\n", 4);
  const size_t head = (size_t)(end - link->rx) + 4;
  memmove(link->rx, link->rx + head, link->rx_len - head);
  link->rx_len -= head;
  char event[1024];
  int at = snprintf(event, sizeof(event), "{\"type\": \"bus_request\", \"payload\": {\"config\": {\"can_filters\": [");
  for (int i = 0; i < n_filters; ++i)
    at += snprintf(event + at, sizeof(event) - (size_t)at, "%s{\"can_id\": %u, \"can_mask\": %u, \"extended\": false}",
                   i ? ", " : "", filters[i].id, filters[i].mask);
  at += snprintf(event + at, sizeof(event) - (size_t)at, "], \"receive_own_messages\": false}}}");
  if (ws_send(link->fd, OP_TEXT, (const unsigned char *)event, (size_t)at) < 0 ||
      read_until(link, "bus_response", 5.0) < 0) {
    snprintf(error, error_size, "the bus server at %s:%d did not take the bus request", host, port);
    close(link->fd);
    return -1;
  }
  int opcode;
  unsigned char payload[1024];
  size_t length;
  ws_take(link, &opcode, payload, &length, sizeof(payload)); /* the bus_response */
  fcntl(link->fd, F_SETFL, fcntl(link->fd, F_GETFL) | O_NONBLOCK);
  return 0;
}

int can_link_send(can_link *link, uint32_t id, const uint8_t *data, int length) {
  int failed;
  if (link->remote) {
    unsigned char frame[FRAME_HEADER + 8];
    frame[0] = BINARY_MESSAGE;
    double stamp = wall_s(); /* the sender's stamp: the server queues the frame at it */
    uint64_t bits;
    memcpy(&bits, &stamp, sizeof(bits));
    for (int i = 0; i < 8; ++i) frame[1 + i] = (unsigned char)(bits >> (56 - 8 * i));
    for (int i = 0; i < 4; ++i) frame[9 + i] = (unsigned char)(id >> (24 - 8 * i));
    frame[13] = (unsigned char)length;
    frame[14] = 0;
    memcpy(frame + FRAME_HEADER, data, (size_t)length);
    failed = ws_send(link->fd, OP_BINARY, frame, FRAME_HEADER + (size_t)length) < 0;
  } else {
    struct can_frame frame;
    memset(&frame, 0, sizeof(frame));
    frame.can_id = id;
    frame.can_dlc = (unsigned char)length;
    memcpy(frame.data, data, (size_t)length);
    failed = write(link->fd, &frame, sizeof(frame)) != (ssize_t)sizeof(frame);
    if (failed && errno == ENOBUFS) { /* the queue is full for a moment: one retry */
      struct pollfd p = {link->fd, POLLOUT, 0};
      poll(&p, 1, 5);
      failed = write(link->fd, &frame, sizeof(frame)) != (ssize_t)sizeof(frame);
    }
  }
  if (failed) ++link->send_failures;
  else ++link->sent;
  return failed ? -1 : 0;
}

int can_link_receive(can_link *link, uint32_t *id, uint8_t data[8], int *length) {
  if (!link->remote) {
    struct can_frame frame;
    const ssize_t n = read(link->fd, &frame, sizeof(frame));
    if (n < 0) return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? 0 : -1;
    if (n != (ssize_t)sizeof(frame)) return 0;
    const int odd = (frame.can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)) != 0;
    *id = frame.can_id & CAN_SFF_MASK;
    *length = odd ? -1 : frame.can_dlc;
    memcpy(data, frame.data, 8);
    return 1;
  }
  for (;;) {
    int opcode;
    unsigned char payload[FRAME_HEADER + 64 + 1024];
    size_t got;
    if (ws_take(link, &opcode, payload, &got, sizeof(payload))) {
      if (opcode == OP_CLOSE) return -1;
      if (opcode == OP_PING) {
        ws_send(link->fd, OP_PONG, payload, got < 125 ? got : 125);
        continue;
      }
      if (opcode != OP_BINARY || got < FRAME_HEADER || payload[0] != BINARY_MESSAGE) continue;
      uint32_t frame_id = 0;
      for (int i = 0; i < 4; ++i) frame_id = (frame_id << 8) | payload[9 + i];
      const int dlc = payload[13], flags = payload[14];
      *id = frame_id;
      *length = (flags & (FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR | FLAG_FD)) || dlc > 8 ? -1 : dlc;
      memset(data, 0, 8);
      if (*length > 0) memcpy(data, payload + FRAME_HEADER, (size_t)(got - FRAME_HEADER < 8 ? got - FRAME_HEADER : 8));
      return 1;
    }
    const ssize_t n = recv(link->fd, link->rx + link->rx_len, sizeof(link->rx) - link->rx_len, 0);
    if (n == 0) return -1;
    if (n < 0) return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? 0 : -1;
    link->rx_len += (size_t)n;
  }
}

int can_link_wait(can_link *link, double timeout_s) {
  size_t at, size;
  if (link->remote && ws_frame_bounds(link, &at, &size)) return 1;
  struct pollfd p = {link->fd, POLLIN, 0};
  struct timespec ts;
  if (timeout_s < 0) timeout_s = 0;
  ts.tv_sec = (time_t)timeout_s;
  ts.tv_nsec = (long)((timeout_s - (double)ts.tv_sec) * 1e9);
  return ppoll(&p, 1, &ts, NULL);
}

void can_link_close(can_link *link) {
  if (link->fd >= 0) close(link->fd);
  link->fd = -1;
}
