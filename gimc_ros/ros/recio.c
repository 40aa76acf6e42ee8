/* The recorder's receive loop in C: every message of its subscriptions taken serialised as it
 * arrives, without the GIL, into one of two buffers; Python swaps them and writes the full one
 * into the bag (gimc_ros/ros/recorder.py).
 *
 * In Python the same loop cost ~128 us of one core per message (5 kHz of messages: 64 % of a
 * core): beside a CPU hog the recorder fell seconds behind and its readers' histories dropped
 * thousands of samples. Here a take costs a few microseconds and the loop thread can run at
 * SCHED_FIFO; the bag writer (3.4 us per message) runs in Python, in batches.
 *
 * A record in a buffer: uint32 topic index, uint32 length, int64 receive time (ns since the
 * epoch: the DDS reception timestamp, else the clock at the take), the CDR bytes, padded to 8.
 * A message that does not fit the buffer being filled is counted in dropped[topic], never
 * blocks the loop. Subscriptions are rclpy's own (their rcl pointers, from HotReader). */
#define _GNU_SOURCE
#include <rcl/rcl.h>
#include <rcl/error_handling.h>
#include <rmw/serialized_message.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define MAX_SUBS 32
#define HDR 16

typedef struct {
  rcl_context_t *ctx; int n; rcl_subscription_t *subs[MAX_SUBS];
  rcl_wait_set_t ws; rcl_guard_condition_t gc; int ready; volatile int stop;
  rcl_serialized_message_t rx;
  pthread_mutex_t mu;
  uint8_t *buf[2]; size_t cap, len[2]; int fill;  /* buf[fill] is being filled, under mu */
  int64_t taken[MAX_SUBS], dropped[MAX_SUBS];
} rio_t;

static int64_t real_ns(void) { struct timespec t; clock_gettime(CLOCK_REALTIME, &t); return t.tv_sec * 1000000000LL + t.tv_nsec; }

rio_t *rio_new(int64_t cap) {
  if (cap < 4096) return NULL;
  rio_t *h = calloc(1, sizeof *h);
  if (!h) return NULL;
  h->buf[0] = malloc((size_t)cap); h->buf[1] = malloc((size_t)cap);
  if (!h->buf[0] || !h->buf[1]) { free(h->buf[0]); free(h->buf[1]); free(h); return NULL; }
  h->cap = (size_t)cap;
  pthread_mutex_init(&h->mu, NULL);
  return h;
}

void rio_free(rio_t *h) {
  if (!h) return;
  if (h->ready) {
    rcl_wait_set_fini(&h->ws); rcl_guard_condition_fini(&h->gc); rmw_serialized_message_fini(&h->rx);
    rcutils_reset_error();
  }
  pthread_mutex_destroy(&h->mu);
  free(h->buf[0]); free(h->buf[1]); free(h);
}

/* Before rio_run: the context and the subscriptions (index = topic index in the records). */
int rio_attach(rio_t *h, void *ctx, void **subs, int n) {
  if (h->ready || n < 1 || n > MAX_SUBS) return -1;
  h->ctx = ctx; h->n = n;
  for (int i = 0; i < n; i++) h->subs[i] = subs[i];
  rcl_allocator_t al = rcl_get_default_allocator();
  h->rx = rmw_get_zero_initialized_serialized_message();
  if (rmw_serialized_message_init(&h->rx, 4096, &al) != RMW_RET_OK) return -2;
  h->gc = rcl_get_zero_initialized_guard_condition();
  rcl_guard_condition_options_t go = rcl_guard_condition_get_default_options();
  if (rcl_guard_condition_init(&h->gc, ctx, go) != RCL_RET_OK) {
    rcutils_reset_error(); rmw_serialized_message_fini(&h->rx); return -3;
  }
  h->ws = rcl_get_zero_initialized_wait_set();
  if (rcl_wait_set_init(&h->ws, (size_t)n, 1, 0, 0, 0, 0, ctx, al) != RCL_RET_OK) {
    rcutils_reset_error(); rcl_guard_condition_fini(&h->gc); rmw_serialized_message_fini(&h->rx); return -4;
  }
  h->ready = 1;
  return 0;
}

/* Once per message: append it to the buffer being filled, or count it dropped. */
static void put(rio_t *h, int i, int64_t t_ns) {
  size_t len = h->rx.buffer_length, need = HDR + ((len + 7) & ~(size_t)7);
  pthread_mutex_lock(&h->mu);
  int f = h->fill;
  if (h->len[f] + need > h->cap) { h->dropped[i]++; pthread_mutex_unlock(&h->mu); return; }
  uint8_t *p = h->buf[f] + h->len[f];
  uint32_t ti = (uint32_t)i, tl = (uint32_t)len;
  memcpy(p, &ti, 4); memcpy(p + 4, &tl, 4); memcpy(p + 8, &t_ns, 8); memcpy(p + HDR, h->rx.buffer, len);
  h->len[f] += need; h->taken[i]++;
  pthread_mutex_unlock(&h->mu);
}

/* Every waiting message of every subscription; the count taken. */
static int take_all(rio_t *h) {
  int got = 0;
  for (int i = 0; i < h->n; i++) {
    for (;;) {
      rmw_message_info_t info = rmw_get_zero_initialized_message_info();
      if (rcl_take_serialized_message(h->subs[i], &h->rx, &info, NULL) != RCL_RET_OK) { rcutils_reset_error(); break; }
      put(h, i, info.received_timestamp > 0 ? info.received_timestamp : real_ns());
      got++;
    }
  }
  return got;
}

/* The loop (a Python thread calls it; ctypes releases the GIL): wait, take, until rio_stop; then
 * one last pass, so what arrived before the stop is in the buffers. 0, or a negative rcl error. */
int rio_run(rio_t *h) {
  if (!h->ready) return -1;
  while (!h->stop) {
    rcl_wait_set_clear(&h->ws);
    for (int i = 0; i < h->n; i++) rcl_wait_set_add_subscription(&h->ws, h->subs[i], NULL);
    rcl_wait_set_add_guard_condition(&h->ws, &h->gc, NULL);
    rcl_ret_t r = rcl_wait(&h->ws, 100000000LL);
    if (r != RCL_RET_OK && r != RCL_RET_TIMEOUT) {
      rcutils_reset_error();
      if (!rcl_context_is_valid(h->ctx)) return -3;
      struct timespec d = {0, 1000000};
      nanosleep(&d, NULL);  /* never a hot spin on a failing wait */
    }
    take_all(h);
  }
  take_all(h);
  return 0;
}

/* From any thread: the loop returns after its last pass. */
void rio_stop(rio_t *h) {
  h->stop = 1;
  if (h->ready) { rcl_trigger_guard_condition(&h->gc); rcutils_reset_error(); }
}

/* The consumer (one thread): hand over the filled buffer, filling the other from now on. *out is
 * valid until the next swap; returns its length in bytes. */
int64_t rio_swap(rio_t *h, uint8_t **out) {
  pthread_mutex_lock(&h->mu);
  int f = h->fill;
  h->fill = 1 - f; h->len[1 - f] = 0;
  *out = h->buf[f];
  int64_t n = (int64_t)h->len[f];
  pthread_mutex_unlock(&h->mu);
  return n;
}

/* Per topic index: messages taken and dropped (buffer full). */
void rio_counts(rio_t *h, int64_t *taken, int64_t *dropped) {
  pthread_mutex_lock(&h->mu);
  for (int i = 0; i < h->n; i++) { taken[i] = h->taken[i]; dropped[i] = h->dropped[i]; }
  pthread_mutex_unlock(&h->mu);
}
