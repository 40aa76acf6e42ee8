/* The plant's 1 kHz I/O in C (issue 10): one call per sample, without the GIL.
 *
 * pio_cycle(): sleep to the tick's wake-up instant (absolute, CLOCK_MONOTONIC), busy-wait the
 * last microseconds to the deadline t_k, patch the stamp and the gap into the serialised
 * sensor_msgs/Range template (gimc_ros/ros/cdr.py RangePacker), publish it, then wait on the
 * command subscription (an rcl wait set of its own) until the command echoing t_k arrives or
 * ``until_ns``, taking every command meanwhile. Each command taken goes through the book
 * (pio_attach_book): queued in the C simulator (simstep.c ms_command) at its arrival offset and
 * counted there, by book_apply, the rules of plant_sim_node/hotpath.py PlantHotPath._apply
 * (tests/test_plant_book.py holds the two equal); its stamp, effort[0], arrival and the sample
 * it first answers also go to the caller's pio_out_t (for the probes). The caller integrates
 * the sample after the call. A wake-up later than ``stall_ns`` after the deadline returns
 * PIO_STALLED before anything is published: the caller moves its schedule on and calls again
 * with the new deadline and stamp.
 *
 * pio_state() publishes the monitoring stream true_state (a serialised sensor_msgs/JointState
 * template, gimc_ros/ros/cdr.py StatePacker: stamp and three values patched); the caller calls
 * it after pio_cycle, so that it never delays a command.
 *
 * Endpoints are rclpy's own (their rcl pointers); nothing here allocates after pio_attach,
 * logs or blocks but in the sleep and the wait. */
#define _GNU_SOURCE
#include <rcl/rcl.h>
#include <rcl/error_handling.h>
#include <rmw/serialized_message.h>
#include <errno.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define NS 1000000000LL
#define MAX_CMDS 32
#define RING 4096 /* plant_native.py RING */
#define JS_SIZE 60
#define JS_OFF_EFFORT 52
enum { PIO_OK = 0, PIO_STALLED = 1, PIO_STOPPED = -3 };

/* What one call took and measured (a ctypes Structure on the Python side: plant_native.Out). */
typedef struct {
  int64_t woke_ns, pub0_ns, pub1_ns;  /* wake-up, publish call start and end (monotonic) */
  int64_t n;                          /* commands taken */
  int64_t got;                        /* 1 if the command echoing the stamp was among them */
  int64_t sec[MAX_CMDS], nsec[MAX_CMDS], arrival_ns[MAX_CMDS];
  double current[MAX_CMDS];           /* effort[0]; NaN: no effort */
  int64_t first_j[MAX_CMDS];          /* with a book: the sample this first answer is to, else -1 */
  int64_t applied_ns[MAX_CMDS];       /* with a book: when it was queued (monotonic) */
} pio_out_t;

/* The plant's command bookkeeping (a ctypes Structure: plant_native.Book; the Python path keeps
 * its counts in the same structure). */
typedef struct {
  int64_t started, k, t0_ns, t0_wall_ns, period_ns, late_ns, substeps;  /* set by the caller */
  double sim_per_wall;                /* simulated time per wall-clock time */
  int64_t published;                  /* samples published (counted before their answers can be) */
  int64_t commands, answered, unmatched, warm_answers, late_commands, late_max, runts;
  int64_t lat_n;                      /* transports ever written to lat */
  int64_t lat[RING];                  /* command transport latency (arrival - t_j), ns */
  uint8_t flags[RING];                /* sample j answered */
  void *sim;                          /* the simulator's state (simstep.c ms_t) */
  void (*command)(void *, double, double);  /* simstep.c ms_command */
  const int64_t *substep;             /* &ms_t.substep */
} pio_book_t;

typedef struct {
  rcl_context_t *ctx; rcl_subscription_t *sub; rcl_publisher_t *pub;
  rcl_wait_set_t ws; int ready;
  rcl_serialized_message_t rx, m_gap;
  uint8_t gap[256]; size_t off_range;
  rcl_publisher_t *pub_state; rcl_serialized_message_t m_state;  /* true_state (pio_attach_state) */
  uint8_t state[256]; size_t off_state[3];
  pio_out_t *out;
  pio_book_t *book;                   /* NULL: nothing is queued or counted (the caller attaches one) */
} pio_t;

static int64_t mono_ns(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * NS + t.tv_nsec; }

static void sleep_until(int64_t t) {
  struct timespec ts = {t / NS, t % NS};
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
}

static uint32_t u32_at(const uint8_t *b, size_t off) { uint32_t v; memcpy(&v, b + off, 4); return v; }
static size_t align(size_t off, size_t n) { return 4 + (off - 4 + n - 1) / n * n; }  /* CDR origin at byte 4 */

/* effort[0] of any serialised JointState (cdr.unpack_command: the 60-byte fast path, else the
 * general layout); NaN when there is none or the message is malformed. */
static double effort0(const uint8_t *b, size_t len) {
  double e = NAN;
  if (len == JS_SIZE && b[36] == 0 && b[40] == 0 && b[44] == 1) { memcpy(&e, b + JS_OFF_EFFORT, 8); return e; }
  size_t off = 12;
  if (off + 4 > len) return NAN;
  off = align(off + 4 + u32_at(b, off), 4);  /* frame_id */
  if (off + 4 > len) return NAN;
  uint32_t names = u32_at(b, off); off += 4;
  for (uint32_t i = 0; i < names; i++) {
    if (off + 4 > len) return NAN;
    off = align(off + 4 + u32_at(b, off), 4);
  }
  for (int s = 0; s < 3; s++) {  /* position, velocity, effort */
    off = align(off, 4);
    if (off + 4 > len) return NAN;
    uint32_t n = u32_at(b, off); off += 4;
    if (n) off = align(off, 8);
    if (n > len || off + 8 * (size_t)n > len) return NAN;
    if (s == 2 && n) memcpy(&e, b + off, 8);
    off += 8 * (size_t)n;
  }
  return e;
}

static int64_t floor_div(int64_t a, int64_t b) { return a >= 0 ? a / b : -((-a + b - 1) / b); }

/* Once per command: PlantHotPath._apply's real-time branch, rule for rule (the same integer and
 * floating-point operations in the same order). Returns the sample j this is the first answer
 * to, else -1 (a warm-up or late warm-up answer, NaN, unmatched, or a repeat). */
int64_t book_apply(pio_book_t *b, int32_t sec, uint32_t nsec, double current, int64_t now) {
  if (!b->started || current != current) {  /* before sample 0 (a warm-up answer), or no effort */
    b->warm_answers += current == current;
    return -1;
  }
  __atomic_fetch_add(&b->commands, 1, __ATOMIC_RELEASE);
  const int64_t P = b->period_ns;
  int64_t j = floor_div((int64_t)sec * NS + nsec - b->t0_wall_ns + P / 2, P);
  if (j < 0) return -1;  /* a late answer to the warm-up: never applied */
  double lat = (double)(now - (b->t0_ns + *b->substep / b->substeps * P)) * 1e-9 * b->sim_per_wall;
  b->command(b->sim, current, lat > 0.0 ? lat : 0.0);
  if (!(b->k - j >= 0 && b->k - j < RING)) {  /* answers no recent sample: applied like any command */
    b->unmatched++;
    return -1;
  }
  int first = !b->flags[j % RING];
  int64_t transport = now - (b->t0_ns + j * P);
  b->lat[b->lat_n % RING] = transport;
  b->lat_n++;
  if (!first) return -1;
  if (transport > b->late_ns) {
    b->late_commands++;
    if (transport > b->late_max) b->late_max = transport;
  }
  b->flags[j % RING] = 1;
  __atomic_fetch_add(&b->answered, 1, __ATOMIC_RELEASE);  /* the executor reads it without the GIL */
  return j;
}

/* Take every waiting command into out (and through the book, if attached); 1 if one echoes want_ns. */
static int take_all(pio_t *h, int64_t want_ns) {
  pio_out_t *o = h->out;
  int got = 0;
  for (;;) {
    rmw_message_info_t info;
    if (rcl_take_serialized_message(h->sub, &h->rx, &info, NULL) != RCL_RET_OK) { rcutils_reset_error(); break; }
    int64_t now = mono_ns();
    const uint8_t *b = h->rx.buffer; size_t len = h->rx.buffer_length;
    if (len < 12) { if (h->book) h->book->runts++; continue; }  /* a runt: no stamp, dropped */
    int32_t sec; uint32_t nsec;
    memcpy(&sec, b + 4, 4); memcpy(&nsec, b + 8, 4);
    double e = effort0(b, len);
    if ((int64_t)sec * NS + nsec == want_ns) got = 1;
    int64_t j = h->book ? book_apply(h->book, sec, nsec, e, now) : -1;
    if (o->n >= MAX_CMDS) continue;  /* a flood: applied (with a book), not listed */
    int64_t i = o->n++;
    o->sec[i] = sec; o->nsec[i] = nsec; o->arrival_ns[i] = now; o->current[i] = e;
    o->first_j[i] = j; o->applied_ns[i] = h->book ? mono_ns() : 0;
  }
  return got;
}

/* Wait until a command echoing want_ns was taken or until_ns (no wait if until_ns has passed). */
static int wait_command(pio_t *h, int64_t want_ns, int64_t until_ns) {
  pio_out_t *o = h->out;
  o->got = take_all(h, want_ns);
  while (!o->got) {
    int64_t left = until_ns - mono_ns();
    if (left <= 0) break;
    rcl_wait_set_clear(&h->ws);
    rcl_wait_set_add_subscription(&h->ws, h->sub, NULL);
    rcl_ret_t r = rcl_wait(&h->ws, left);
    if (r != RCL_RET_OK && r != RCL_RET_TIMEOUT) {
      rcutils_reset_error();
      if (!rcl_context_is_valid(h->ctx)) return PIO_STOPPED;
      break;
    }
    o->got = take_all(h, want_ns);
  }
  return PIO_OK;
}

pio_t *pio_new(void) { return calloc(1, sizeof(pio_t)); }

void pio_free(pio_t *h) {
  if (!h) return;
  if (h->ready) { rcl_wait_set_fini(&h->ws); rmw_serialized_message_fini(&h->rx); }
  free(h);
}

/* The endpoints, the Range template (its range field at off_range) and where results go. */
int pio_attach(pio_t *h, void *ctx, void *sub, void *pub, const uint8_t *tmpl, int len, int off_range, pio_out_t *out) {
  if (len > (int)sizeof h->gap || off_range < 12 || off_range + 4 > len) return -1;
  h->ctx = ctx; h->sub = sub; h->pub = pub; h->out = out;
  memcpy(h->gap, tmpl, (size_t)len); h->off_range = (size_t)off_range;
  rcl_allocator_t al = rcl_get_default_allocator();
  h->m_gap.buffer = h->gap; h->m_gap.buffer_length = h->m_gap.buffer_capacity = (size_t)len; h->m_gap.allocator = al;
  h->rx = rmw_get_zero_initialized_serialized_message();
  if (rmw_serialized_message_init(&h->rx, 1024, &al) != RMW_RET_OK) return -2;
  h->ws = rcl_get_zero_initialized_wait_set();
  rcl_ret_t r = rcl_wait_set_init(&h->ws, 1, 0, 0, 0, 0, 0, h->ctx, al);
  if (r != RCL_RET_OK) { rcutils_reset_error(); rmw_serialized_message_fini(&h->rx); return (int)r; }
  h->ready = 1;
  return 0;
}

/* The true_state publisher and its JointState template (position, velocity, effort[0] at off_*). */
int pio_attach_state(pio_t *h, void *pub, const uint8_t *tmpl, int len, int off_x, int off_v, int off_i) {
  int offs[3] = {off_x, off_v, off_i};
  if (len > (int)sizeof h->state) return -1;
  for (int j = 0; j < 3; j++) {
    if (offs[j] < 12 || offs[j] + 8 > len) return -1;
    h->off_state[j] = (size_t)offs[j];
  }
  memcpy(h->state, tmpl, (size_t)len);
  h->m_state.buffer = h->state; h->m_state.buffer_length = h->m_state.buffer_capacity = (size_t)len;
  h->m_state.allocator = rcl_get_default_allocator();
  h->pub_state = pub;
  return 0;
}

/* The bookkeeping: from now on every command taken is queued in book->sim and counted. */
void pio_attach_book(pio_t *h, pio_book_t *book) { h->book = book; }

/* Once per sample (real time): sleep to wake_ns; PIO_STALLED if that was more than stall_ns
 * after deadline_ns; else spin to deadline_ns, publish (stamp sec/nsec, range gap_m), and wait
 * for the command echoing the stamp until until_ns. */
int pio_cycle(pio_t *h, int64_t wake_ns, int64_t deadline_ns, int64_t stall_ns, int32_t sec, uint32_t nsec,
              float gap_m, int64_t until_ns) {
  pio_out_t *o = h->out;
  o->n = 0; o->got = 0;
  if (!h->ready) return -1;
  sleep_until(wake_ns);
  int64_t now = mono_ns();
  o->woke_ns = now;
  if (now - deadline_ns > stall_ns) return PIO_STALLED;
  while (now < deadline_ns) now = mono_ns();
  memcpy(h->gap + 4, &sec, 4); memcpy(h->gap + 8, &nsec, 4); memcpy(h->gap + h->off_range, &gap_m, 4);
  o->pub0_ns = now;
  rcl_publish_serialized_message(h->pub, &h->m_gap, NULL);
  o->pub1_ns = mono_ns();
  if (h->book) __atomic_fetch_add(&h->book->published, 1, __ATOMIC_RELEASE);  /* before its answer */
  return wait_command(h, (int64_t)sec * NS + nsec, until_ns);
}

/* Once per sample when due, after the commands are queued: true_state with the gap's stamp
 * sec/nsec and the true gap x_m, velocity v_m_s and current i_A at t_k. -1 if not attached. */
int pio_state(pio_t *h, int32_t sec, uint32_t nsec, double x_m, double v_m_s, double i_A) {
  if (!h->pub_state) return -1;
  double val[3] = {x_m, v_m_s, i_A};
  memcpy(h->state + 4, &sec, 4); memcpy(h->state + 8, &nsec, 4);
  for (int j = 0; j < 3; j++) memcpy(h->state + h->off_state[j], &val[j], 8);
  if (rcl_publish_serialized_message(h->pub_state, &h->m_state, NULL) != RCL_RET_OK) { rcutils_reset_error(); return -2; }
  return 0;
}

/* The structures' sizes (plant_native.load checks them against the ctypes mirrors). */
int64_t pio_out_size(void) { return (int64_t)sizeof(pio_out_t); }
int64_t pio_book_size(void) { return (int64_t)sizeof(pio_book_t); }

/* The offset of pio_book_t's i-th field, in declaration order; -1 past the last. */
int64_t pio_book_offset(int i) {
  static const size_t off[] = {
    offsetof(pio_book_t, started), offsetof(pio_book_t, k), offsetof(pio_book_t, t0_ns),
    offsetof(pio_book_t, t0_wall_ns), offsetof(pio_book_t, period_ns), offsetof(pio_book_t, late_ns),
    offsetof(pio_book_t, substeps), offsetof(pio_book_t, sim_per_wall), offsetof(pio_book_t, published),
    offsetof(pio_book_t, commands), offsetof(pio_book_t, answered), offsetof(pio_book_t, unmatched),
    offsetof(pio_book_t, warm_answers), offsetof(pio_book_t, late_commands), offsetof(pio_book_t, late_max),
    offsetof(pio_book_t, runts), offsetof(pio_book_t, lat_n), offsetof(pio_book_t, lat), offsetof(pio_book_t, flags),
    offsetof(pio_book_t, sim), offsetof(pio_book_t, command), offsetof(pio_book_t, substep)};
  return i < 0 || i >= (int)(sizeof off / sizeof off[0]) ? -1 : (int64_t)off[i];
}

/* The command parser alone (tests/test_native.py against cdr.unpack_command). */
double pio_effort0(const uint8_t *b, int64_t len) { return len < 12 ? NAN : effort0(b, (size_t)len); }
