/* The plant's 1 kHz I/O in C (issue 10): whole samples in one call, without the GIL.
 *
 * pio_cycle(): sleep to the tick's wake-up instant (absolute, CLOCK_MONOTONIC), busy-wait the
 * last microseconds to the deadline t_k, patch the stamp and the gap into the serialised
 * sensor_msgs/Range template (gimc_ros/ros/cdr.py RangePacker), publish it, then wait on the
 * command subscription (an rcl wait set of its own) until the command echoing t_k arrives or
 * ``until_ns``, taking every command meanwhile. Each command taken goes through the book
 * (pio_attach_book): queued in the C simulator (simstep.c ms_command) at its arrival offset and
 * counted there, by book_apply, the rules of plant_sim_node/hotpath.py PlantHotPath._apply
 * (tests/test_plant_book.py holds the two equal); its stamp, effort[0], arrival and the sample
 * it first answers also go to the caller's pio_out_t (for the probes). The caller (pio_run, or
 * Python after a stall) integrates the next sample after the call. A wake-up later than ``stall_ns`` after the deadline returns
 * PIO_STALLED before anything is published: the caller moves its schedule on and calls again
 * with the new deadline and stamp.
 *
 * pio_run() runs whole samples (issue 10: the plant's CPU): after sample k's cycle, it records
 * the sample (lateness, probes, trace row, true_state), integrates the next (simstep.c ms_advance
 * through a pointer) and measures it (the simulator's seeded noise block), sample after sample,
 * as plant_sim_node's _sample and _sample_native do, in their order. It hands back to Python at
 * a sample that needs it: a parameter change or reset queued (``poke``), a scenario event or the
 * run's end (``stop_k``), the noise block used up, a late command to announce, a contact event,
 * a stall, a stop. tests/test_plant_run.py holds its rules to the Python's.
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

#include "simstep.h"

#define NS 1000000000LL
#define MAX_CMDS 32
#define RING 4096 /* plant_native.py RING */
#define JS_SIZE 60
#define JS_OFF_EFFORT 52
enum { PIO_OK = 0, PIO_STALLED = 1, PIO_STOPPED = -3 };
enum { RUN_DONE = 0, RUN_STALLED = 1, RUN_EVENTS = 2 };  /* pio_run: why it handed back */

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

/* The real-time sample loop's state (a ctypes Structure: plant_native.Run). The schedule is
 * gimc_ros/sim/ticks.py TickSchedule's, copied in before pio_run and back after; the sample
 * step's parameters are set by the caller on entry (they change only in samples Python runs);
 * the lateness record, the probes and the trace rows are written by both paths. */
typedef struct {
  int64_t t0_ns, k, lead_ns, spin_ns, over_ns, skipped_ns;             /* the schedule (copied) */
  int64_t period_ns, lead_min, lead_max, lead_up, lead_down, spin_budget_ns, stall_ns, cutoff_ns, adapt;  /* set once */
  ms_t *sim;                                                           /* the simulator (simstep.c) */
  void (*advance)(ms_t *, int64_t, double, double);                   /* simstep.c ms_advance */
  double k_m, g0, sensor_gain, sensor_bias_m, noise_std_m, gap_min_m, gap_max_m;
  const double *noise; int64_t noise_n, noise_i;                       /* the simulator's noise block */
  int64_t stop_k, state_every, late_every, late_post_k;                /* hand back before stop_k, ... */
  int64_t stop, poke;                 /* set by other threads: stop, or a parameter change or reset queued */
  double gap;                         /* RUN_STALLED: sample k's measured gap */
  int64_t late_n, late_ticks, max_late_ns, max_late_k;                 /* the wake-up lateness record */
  int64_t late[RING];
  double *probe[6]; int64_t probe_cap;   /* --stats-out (NULL: none): slot, late, lat, pub, rtt, apply */
  int64_t *tr_keys, *tr_stamps; double *tr_values; int64_t tr_cap, tr_n;  /* --trace-out (NULL: none) */
} pio_run_t;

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

/* ---------------------------------------------------------------- the sample loop (pio_run) */
enum { P_SLOT, P_LATE, P_LAT, P_PUB, P_RTT, P_APPLY };  /* r->probe[]: plant_sim_node's probe names */

/* Once per sample: TickSchedule.woke for the wake-up at now_ns of sample r->k, when it was no
 * stall: the lead tracks the p95 of the sleeps' lateness, within the busy-wait budget. 1 if it
 * was a stall (only over_ns set: the caller's TickSchedule skips). */
int pio_tick_woke(pio_run_t *r, int64_t now_ns) {
  int64_t over = now_ns - (r->t0_ns + r->k * r->period_ns);
  r->over_ns = over;
  if (over > r->stall_ns) return 1;
  if (r->adapt) {
    r->spin_ns += ((over < 0 ? -over : 0) - r->spin_ns) >> 6;  /* an arithmetic shift, as Python's >> */
    int64_t lead = r->lead_ns + (over > 0 && r->spin_ns <= r->spin_budget_ns ? r->lead_up : -r->lead_down);
    r->lead_ns = lead < r->lead_min ? r->lead_min : (lead > r->lead_max ? r->lead_max : lead);
  }
  return 0;
}

/* Once per sample: MaglevSimulator.measure (sensor_gain x gap + bias + noise, clamped to the
 * sensor's range), the noise from the simulator's block (the caller refills it: RUN_DONE). */
double pio_measure(pio_run_t *r) {
  double y = r->sensor_gain * r->sim->gap_m + r->sensor_bias_m + r->noise_std_m * r->noise[r->noise_i++];
  return y < r->gap_min_m ? r->gap_min_m : (y > r->gap_max_m ? r->gap_max_m : y);
}

static void probe_put(pio_run_t *r, int which, int64_t i, double v) {
  if (i >= 0 && i < r->probe_cap) r->probe[which][i] = v;
}

/* Once per sample: PlantHotPath._record_lateness (the Python path writes the same fields). */
static void record_late(pio_run_t *r, int64_t k, int64_t late) {
  r->late[r->late_n % RING] = late;
  __atomic_store_n(&r->late_n, r->late_n + 1, __ATOMIC_RELEASE);  /* the executor reads the ring */
  if (r->probe[P_LATE]) probe_put(r, P_LATE, k, (double)late);
  if (late > r->period_ns / 2) r->late_ticks++;
  if (late > r->max_late_ns) { r->max_late_ns = late; r->max_late_k = k; }
}

/* Once per sample (pio_run, after sample r->k's cycle): the next sample, plant_sim_node's _sample
 * without the rare parts: [t_k, t_{k+1}] integrated (simstep.c ms_advance), then, unless a
 * contact event needs Python (RUN_EVENTS), measured into r->gap and marked unanswered (RUN_DONE).
 * No rcl: tests/test_plant_run.py drives it against the Python simulator. */
int pio_next(pio_run_t *r, pio_book_t *b) {
  const int64_t k = ++r->k;
  r->advance(r->sim, b->substeps, r->k_m, r->g0);
  if (r->sim->n_events) return RUN_EVENTS;
  r->gap = pio_measure(r);
  b->flags[k % RING] = 0;
  b->k = k;
  return RUN_DONE;
}

/* Once per run of samples (real time, native): sample r->k's cycle (its gap measured by the
 * caller), then sample after sample while none needs Python, each integrated (ms_advance),
 * measured, published, answered and recorded here as plant_sim_node's _sample and
 * _sample_native do it, in their order. Hands back RUN_DONE at the end of sample r->k when the
 * next needs Python (stop, a queued change or reset, stop_k, the noise block used up, a late
 * command to announce); RUN_EVENTS right after integrating sample r->k (a contact event: Python
 * measures that sample); RUN_STALLED when sample r->k woke stalled (nothing published; r->gap
 * its gap); or a negative pio_cycle error. */
int pio_run(pio_t *h, pio_run_t *r, double gap) {
  pio_out_t *o = h->out;
  pio_book_t *b = h->book;
  ms_t *s = r->sim;
  if (!h->ready || !b || !s || !r->advance || r->state_every < 1) return -1;
  const int64_t P = b->period_ns;
  for (int64_t k = r->k;;) {
    const int64_t dl = r->t0_ns + k * P, stamp = b->t0_wall_ns + k * P;
    const int32_t sec = (int32_t)(stamp / NS);
    const uint32_t nsec = (uint32_t)(stamp % NS);
    int rc = pio_cycle(h, dl - r->lead_ns, dl, r->stall_ns, sec, nsec, (float)gap, dl + P - r->cutoff_ns);
    if (rc == PIO_STALLED) { r->gap = gap; return RUN_STALLED; }
    pio_tick_woke(r, o->woke_ns);
    if (rc < 0) return rc;
    if (r->probe[0]) {  /* _sent and _probe_commands */
      probe_put(r, P_PUB, k, (double)(o->pub1_ns - o->pub0_ns));
      probe_put(r, P_SLOT, k, (double)(k + r->skipped_ns / P));
      for (int64_t i = 0; i < o->n; i++) {
        int64_t j = o->first_j[i];
        if (j < 0) continue;
        probe_put(r, P_LAT, j, (double)(o->arrival_ns[i] - (r->t0_ns + j * P)));
        probe_put(r, P_APPLY, j, (double)(o->applied_ns[i] - o->arrival_ns[i]));
        if (j == k) probe_put(r, P_RTT, j, (double)(o->arrival_ns[i] - o->pub0_ns));
      }
    }
    if (k % r->state_every == 0) pio_state(h, sec, nsec, s->gap_m, s->vel_m_s, s->current_A);
    record_late(r, k, o->pub0_ns - dl);
    if (r->tr_keys && r->tr_n < r->tr_cap) {  /* the trace row: the state at t_k */
      int64_t i = r->tr_n++;
      r->tr_keys[i] = k; r->tr_stamps[i] = stamp;
      r->tr_values[3 * i] = gap; r->tr_values[3 * i + 1] = s->gap_m; r->tr_values[3 * i + 2] = s->current_A;
    }
    if (__atomic_load_n(&r->stop, __ATOMIC_ACQUIRE) || __atomic_load_n(&r->poke, __ATOMIC_ACQUIRE) ||
        k + 1 >= r->stop_k || r->noise_i >= r->noise_n || (b->late_max && k - r->late_post_k >= r->late_every))
      return RUN_DONE;
    if (pio_next(r, b) == RUN_EVENTS) return RUN_EVENTS;
    k = r->k;
    gap = r->gap;
  }
}

/* The structures' sizes (plant_native.load checks them against the ctypes mirrors). */
int64_t pio_out_size(void) { return (int64_t)sizeof(pio_out_t); }
int64_t pio_book_size(void) { return (int64_t)sizeof(pio_book_t); }
int64_t pio_run_size(void) { return (int64_t)sizeof(pio_run_t); }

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

/* The offset of pio_run_t's i-th field, in declaration order; -1 past the last. */
int64_t pio_run_offset(int i) {
#define O(f) offsetof(pio_run_t, f)
  static const size_t off[] = {
    O(t0_ns), O(k), O(lead_ns), O(spin_ns), O(over_ns), O(skipped_ns), O(period_ns), O(lead_min), O(lead_max),
    O(lead_up), O(lead_down), O(spin_budget_ns), O(stall_ns), O(cutoff_ns), O(adapt), O(sim), O(advance), O(k_m),
    O(g0), O(sensor_gain), O(sensor_bias_m), O(noise_std_m), O(gap_min_m), O(gap_max_m), O(noise), O(noise_n),
    O(noise_i), O(stop_k), O(state_every), O(late_every), O(late_post_k), O(stop), O(poke), O(gap), O(late_n),
    O(late_ticks), O(max_late_ns), O(max_late_k), O(late), O(probe), O(probe_cap), O(tr_keys), O(tr_stamps),
    O(tr_values), O(tr_cap), O(tr_n)};
#undef O
  return i < 0 || i >= (int)(sizeof off / sizeof off[0]) ? -1 : (int64_t)off[i];
}

/* The command parser alone (tests/test_native.py against cdr.unpack_command). */
double pio_effort0(const uint8_t *b, int64_t len) { return len < 12 ? NAN : effort0(b, (size_t)len); }
