/* The controller's 1 kHz hot path in C, run by one thread without the GIL (issue 10).
 *
 * gh_run(): wait on the gap subscription (an rcl wait set of its own, plus a guard condition the
 * Python side triggers), take the serialised sensor_msgs/Range, step GIMC, publish the command
 * (sensor_msgs/JointState), then r, f and the switch state, all serialised CDR patched into
 * templates the Python packers built (gimc_ros/ros/cdr.py). The watchdog (stale, lost peer),
 * the lateness checks behind the evidence hold, the scenario's reference schedule and the
 * repeated-stamp answer are the same as controller_node.node's Python loop.
 *
 * gh_step(): GimcStepper.step and Switch.update of gimc_ros.control, in the same arithmetic:
 * numpy's own cblas_dgemv (passed in by pointer) for the two products, scalar code in the same
 * order, no FMA contraction (-ffp-contract=off): bit-identical, sample by sample
 * (tests/test_native.py). The Python stepper stays the configuration's source of truth; it posts
 * its configuration here, as a group, at a sample boundary.
 *
 * Python -> loop: gh_post() queues ops under a mutex (priority inheritance) and triggers the
 * guard condition; the loop applies them before its next sample. Loop -> Python: transitions
 * (stale, lost, back, reset, reference, switch, active controller) go to an event ring that
 * gh_wait_event() (a Python thread, GIL released) drains. Nothing on the per-sample path
 * allocates, blocks (but the wait) or logs. */
#define _GNU_SOURCE
#include <rcl/rcl.h>
#include <rcl/error_handling.h>
#include <rcl/guard_condition.h>
#include <rmw/serialized_message.h>
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef void (*dgemv_fn)(int order, int trans, int64_t m, int64_t n, double alpha, const double *a,
                         int64_t lda, const double *x, int64_t incx, double beta, double *y, int64_t incy);

enum { MODE_AUTO, MODE_K0, MODE_K };
enum { RULE_MEMORYLESS, RULE_LATCHED, RULE_HYSTERESIS, RULE_BACKOFF, RULE_EVIDENCE };
/* gimc_ros.control.detector.CAUSES, in order */
enum { C_NONE, C_RESIDUAL, C_ENERGY, C_PERSISTENT, C_RESIDUAL_GATED, C_EVIDENCE_QUIET, C_PROBE,
       C_QUIET_DWELL, C_BELOW_THRESHOLD, C_RESET };
/* ops (gimc_ros/ros/native.py: OPS, same order) */
enum { OP_STOP, OP_COMMANDING, OP_ACTIVATE, OP_RESET, OP_COIL_OFF, OP_REFERENCE, OP_HOLD, OP_SHIFT,
       OP_LOCKSTEP, OP_REF_BEGIN, OP_REF_ADD, OP_REF_END,
       OP_THRESHOLD, OP_ENERGY_TH, OP_PERSIST_TH, OP_STEP_TH, OP_RULE, OP_OFF_RATIO, OP_DWELL,
       OP_PROBE, OP_MAX_DWELL, OP_HOLD_S, OP_QUIET, OP_SETTLE, OP_MODE, OP_INIT, OP_RAMP_RATE,
       OP_SWITCH_RESET, N_OPS };
/* events (native.py: EVENTS, same order) */
enum { EV_STALE, EV_LOST, EV_BACK, EV_RESET, EV_REFERENCE, EV_SWITCH, EV_ACTIVE };
/* active controller codes (native.py: ACTIVE) */
enum { A_K0, A_K, A_K0_K, A_K_K0, A_SAFE };

#define NS 1000000000LL
#define TS_NS 1000000LL
#define MISSED_GAP_NS (TS_NS * 3 / 2)
#define LATE_STAMP_NS (5 * TS_NS)
#define NEVER INT64_MAX
#define RING 4096
#define MAX_OPS 256
#define MAX_EVENTS 256
#define MAX_REFS 1024
#define MAX_N 64

typedef struct { int code; double value; int64_t ivalue; } op_t;
typedef struct { int kind; int code; int64_t stamp; double d[6]; } event_t;

typedef struct {
  /* the stepper's matrices and constants (gimc_ros.control.design.stepper_matrices) */
  int n, m, iy, ir, iu, so0, so1, sq0, sq1, skoq1;
  double Cout[4 * (MAX_N + 3)], Phi[MAX_N * (MAX_N + 3)], xo_seed[MAX_N], v[2][MAX_N + 3], out[4];
  double dt, gap_lo, gap_hi, gap_op, current_op, u_lo, u_hi, a_e, a_s, clip_s, gate_step_m, qd;
  int64_t gate_n, hold_n, hold_max_n, open_n, arm_k;
  /* configuration (posted by the Python stepper) */
  int mode, init; double ramp_rate;
  /* Switch */
  double threshold, energy_threshold, persistent_threshold, step_given, jstep;
  int rule; double off_ratio, dwell_s, probe_s, max_dwell_s, hold_s, quiet_s, settle_s;
  int on; double on_since_s, off_since_s, quiet_since_s; int seen; int64_t sw_switches;
  double current_dwell_s, backoff_factor; int last_cause; double last_t_s, last_abs_r, last_energy, last_slow;
  /* stepper state */
  int cur; int64_t k; double q_gain, energy, slow, ref_prev;
  int64_t gate_until_k, hold_until_k, hold_start_k, open_until_k;
  int64_t bad_measurements, saturated, evidence_holds, held_samples;
  /* StepResult */
  double current_A, residual_f, residual_r, abs_r, res_energy, res_slow; int gated, held, switch_on, valid;
} stepper_t;

typedef struct {
  stepper_t st;
  dgemv_fn dgemv;
  int configured;
  /* rcl */
  rcl_subscription_t *sub; rcl_publisher_t *pub_cmd, *pub_r, *pub_f, *pub_sw; rcl_context_t *ctx;
  rcl_wait_set_t ws; rcl_guard_condition_t gc; int rcl_ready;
  rcl_serialized_message_t rx;
  uint8_t cmd[128], rbuf[32], fbuf[32], swbuf[32]; size_t cmd_len, r_len, f_len, sw_len; int off_effort;
  rcl_serialized_message_t m_cmd, m_r, m_f, m_sw;
  /* node state (controller_node.node.ControllerNode's hot-path fields) */
  int64_t stale_ns, lost_timeout_ns, received, missed, out_of_order, stale_events, lost_events,
      late_samples, own_stalls, switches, last_switch_stamp_ns, last_stamp, last_rx_mono, stall_n,
      stamp_shift_ns, stamp_base;
  int stale, lost, commanding, node_switch_on, active, stop;
  int lockstep;  /* the plant's timing: 1 lockstep, 0 real time, -1 not known yet (no plant_clock) */
  double reference_m, lost_current_A;
  int64_t ref_stamps[MAX_REFS]; double ref_values[MAX_REFS]; int ref_n, ref_i; int64_t ref_next;
  /* statistics rings (ns) and their read marks */
  int64_t lat[RING], step_ns[RING], cb[RING], ring_n, seen[3];
  /* --stats-out probes and --trace-out rows (Python's arrays; NULL: off) */
  double *pr_stamp, *pr_rx, *pr_unpack, *pr_step, *pr_pub, *pr_mon; int64_t pr_cap;
  int64_t *tr_stamps, *tr_keys; double *tr_values; int64_t tr_cap, tr_n;
  /* queues */
  pthread_mutex_t mu; pthread_cond_t cv;
  op_t ops[MAX_OPS]; int ops_n; volatile int ops_pending;
  event_t ev[MAX_EVENTS]; int ev_head, ev_n; int64_t ev_dropped;
} gh_t;

static int64_t mono_ns(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * NS + t.tv_nsec; }
static int64_t real_ns(void) { struct timespec t; clock_gettime(CLOCK_REALTIME, &t); return t.tv_sec * NS + t.tv_nsec; }

/* ------------------------------------------------------------------------------ the stepper */
static void dot(gh_t *h, const double *A, int rows, const double *x, double *y) {
  h->dgemv(101 /* CblasRowMajor */, 111 /* CblasNoTrans */, rows, h->st.m, 1.0, A, h->st.m, x, 1, 0.0, y, 1);
}

/* Switch.step_threshold: J_step, never below J_th (none given: J_th) */
static double jstep_of(const stepper_t *s) {
  return isnan(s->step_given) ? s->threshold : (s->step_given > s->threshold ? s->step_given : s->threshold);
}

static void switch_reset(stepper_t *s) {
  s->on = 0; s->on_since_s = 0.0; s->off_since_s = -1e9; s->quiet_since_s = 0.0; s->seen = 0; s->sw_switches = 0;
  s->current_dwell_s = s->dwell_s; s->backoff_factor = 1.0;
  s->jstep = jstep_of(s);
  s->last_cause = C_RESET; s->last_t_s = 0.0; s->last_abs_r = 0.0; s->last_energy = 0.0; s->last_slow = 0.0;
}

static void stepper_reset(stepper_t *s) {
  memset(s->v, 0, sizeof s->v);
  switch_reset(s);
  s->q_gain = 0.0; s->k = 0; s->energy = s->slow = 0.0; s->ref_prev = 0.0;
  s->gate_until_k = s->hold_until_k = s->hold_start_k = s->open_until_k = 0;
  s->current_A = s->current_op; s->switch_on = 0;
}

/* GimcStepper.hold_evidence */
static void hold_evidence(stepper_t *s, int64_t n) {
  int64_t k = s->k;
  if (n <= 0 || k < s->open_until_k) return;
  if (k >= s->hold_until_k) s->hold_start_k = k;
  int64_t until = k + s->hold_n + n, cap = s->hold_start_k + s->hold_max_n;
  if (until >= cap) { until = cap; s->open_until_k = cap + s->open_n; }
  if (until > s->hold_until_k) { s->hold_until_k = until; s->evidence_holds++; }
}

/* Switch._off */
static int switch_off(stepper_t *s, int quiet, int gated, double abs_r, double t) {
  if (!quiet) {
    s->quiet_since_s = t;
    if (!gated && abs_r > s->off_ratio * s->threshold && t - s->on_since_s >= s->settle_s) s->seen = 1;
  }
  double b = s->backoff_factor;
  if (t - s->quiet_since_s >= s->quiet_s * b && (s->seen || t - s->on_since_s >= s->hold_s * b)) {
    s->last_cause = s->seen ? C_EVIDENCE_QUIET : C_PROBE;
    return 0;
  }
  return 1;
}

/* Switch.update */
static int switch_update(stepper_t *s, double abs_r, double t, double energy, int gated, double slow) {
  int was = s->on, alarm, cause, on;
  if (gated) { alarm = abs_r > s->jstep; cause = C_RESIDUAL_GATED; }
  else if (abs_r > s->threshold) { alarm = 1; cause = C_RESIDUAL; }
  else if (energy > s->energy_threshold) { alarm = 1; cause = C_ENERGY; }
  else if (slow > s->persistent_threshold) { alarm = 1; cause = C_PERSISTENT; }
  else { alarm = 0; cause = C_ENERGY; }
  if (s->rule == RULE_MEMORYLESS) {
    on = alarm;
    if (was && !on) s->last_cause = C_BELOW_THRESHOLD;
  } else if (s->rule == RULE_LATCHED) {
    on = was || alarm;
  } else if (!was) {
    on = alarm;
    if (!on && t - s->off_since_s >= s->probe_s) { s->current_dwell_s = s->dwell_s; s->backoff_factor = 1.0; }
  } else {
    int quiet = !gated && abs_r < s->off_ratio * s->threshold && energy < s->off_ratio * s->energy_threshold
                && slow < s->off_ratio * s->persistent_threshold;
    if (s->rule == RULE_EVIDENCE) on = switch_off(s, quiet, gated, abs_r, t);
    else {
      on = !(quiet && t - s->on_since_s >= s->current_dwell_s);
      if (!on) s->last_cause = C_QUIET_DWELL;
    }
  }
  if (on != was) {
    s->sw_switches++; s->last_t_s = t; s->last_abs_r = abs_r; s->last_energy = energy; s->last_slow = slow;
    if (on) {
      s->last_cause = cause;
      if (t - s->off_since_s < s->probe_s) {
        if (s->rule == RULE_BACKOFF) {
          double d = 2.0 * s->current_dwell_s;
          s->current_dwell_s = d < s->max_dwell_s ? d : s->max_dwell_s;
        } else if (s->rule == RULE_EVIDENCE) {
          double b = 2.0 * s->backoff_factor, lim = s->max_dwell_s / s->hold_s;
          s->backoff_factor = b < lim ? b : lim;
        }
      }
      s->on_since_s = t; s->quiet_since_s = t; s->seen = 0;
    } else {
      s->off_since_s = t;
    }
  }
  s->on = on;
  return on;
}

/* GimcStepper.step: returns 0 for a bad measurement (the previous command held) */
static int step(gh_t *h, double gap, double ref) {
  stepper_t *s = &h->st;
  if (!(s->gap_lo <= gap && gap <= s->gap_hi)) { s->bad_measurements++; s->valid = 0; return 0; }
  s->valid = 1;
  double *v = s->v[s->cur], *out = s->out;
  v[s->iy] = gap - s->gap_op;
  v[s->ir] = ref;
  dot(h, s->Cout, 4, v, out);
  double f = out[0], r = out[1], q = out[2];
  double abs_r = r >= 0.0 ? r : -r;
  int64_t k = s->k;
  double t = (double)k * s->dt;
  double dref = ref - s->ref_prev;
  s->ref_prev = ref;
  if (dref > s->gate_step_m || dref < -s->gate_step_m) s->gate_until_k = k + s->gate_n;
  int gated = k < s->gate_until_k, held = k < s->hold_until_k, armed = k >= s->arm_k, on;
  if (held) s->held_samples++;
  double e = s->energy, sl = s->slow;
  if (armed && !gated && !held) {
    double dfr = f - r, z = dfr * dfr;
    e = e + s->a_e * (z - e);
    sl = sl + s->a_s * ((z < s->clip_s ? z : s->clip_s) - sl);
    s->energy = e; s->slow = sl;
  }
  if (s->mode == MODE_AUTO) {
    if (!armed || (held && !s->on)) on = s->on;
    else on = switch_update(s, abs_r, t, e, gated || held, sl);
  } else {
    on = s->mode == MODE_K;
  }
  if (on && !s->switch_on && s->init && s->q_gain == 0.0 && k) {
    if (s->init >= 2) {
      if (s->init == 2) { for (int i = 0; i < s->skoq1; i++) v[i] = 0.0; }
      else {
        for (int i = s->sq0; i < s->sq1; i++) v[i] = 0.0;
        for (int i = s->so0; i < s->so1; i++) v[i] = s->xo_seed[i - s->so0] * v[s->iy];
      }
      dot(h, s->Cout, 4, v, out);
      f = out[0]; q = out[2];
    } else {
      for (int i = s->sq0; i < s->sq1; i++) v[i] = 0.0;
      q = s->qd * f;
    }
  }
  double g = s->q_gain;
  if (on) g = g + s->ramp_rate < 1.0 ? g + s->ramp_rate : 1.0;
  else g = g - s->ramp_rate > 0.0 ? g - s->ramp_rate : 0.0;
  double u = out[3] + g * q;
  if (u < s->u_lo) { u = s->u_lo; s->saturated++; }
  else if (u > s->u_hi) { u = s->u_hi; s->saturated++; }
  v[s->iu] = u;
  h->dgemv(101, 111, s->n, s->m, 1.0, s->Phi, s->m, v, 1, 0.0, s->v[s->cur ^ 1], 1);
  s->cur ^= 1; s->k = k + 1; s->q_gain = g;
  s->current_A = s->current_op + u; s->residual_f = f; s->residual_r = r; s->abs_r = abs_r;
  s->res_energy = e; s->res_slow = sl; s->gated = gated; s->held = held; s->switch_on = on;
  return 1;
}

/* ------------------------------------------------------------------------------ queues */
static void push_event(gh_t *h, int kind, int code, int64_t stamp, double a, double b, double c, double d, double e, double f) {
  pthread_mutex_lock(&h->mu);
  if (h->ev_n < MAX_EVENTS) {
    event_t *x = &h->ev[(h->ev_head + h->ev_n) % MAX_EVENTS];
    x->kind = kind; x->code = code; x->stamp = stamp;
    x->d[0] = a; x->d[1] = b; x->d[2] = c; x->d[3] = d; x->d[4] = e; x->d[5] = f;
    h->ev_n++;
    pthread_cond_signal(&h->cv);
  } else {
    h->ev_dropped++;
  }
  pthread_mutex_unlock(&h->mu);
}

static void publish_command(gh_t *h, int64_t sec, int64_t nsec, double current) {
  int32_t s32 = (int32_t)sec; uint32_t n32 = (uint32_t)nsec;
  memcpy(h->cmd + 4, &s32, 4); memcpy(h->cmd + 8, &n32, 4); memcpy(h->cmd + h->off_effort, &current, 8);
  rcl_publish_serialized_message(h->pub_cmd, &h->m_cmd, NULL);
}

static void sync_active(gh_t *h) {
  double g = h->st.q_gain;
  int a = h->lost ? A_SAFE : g <= 0.0 ? A_K0 : g >= 1.0 ? A_K : h->node_switch_on ? A_K0_K : A_K_K0;
  if (a != h->active) { h->active = a; push_event(h, EV_ACTIVE, a, 0, 0, 0, 0, 0, 0, 0); }
}

static void ref_schedule_next(gh_t *h) { h->ref_next = h->ref_i < h->ref_n ? h->ref_stamps[h->ref_i] : NEVER; }

static void apply_op(gh_t *h, const op_t *o) {
  stepper_t *s = &h->st;
  double x = o->value;
  switch (o->code) {
    case OP_STOP: h->stop = 1; break;
    case OP_COMMANDING: h->commanding = x != 0.0; break;
    case OP_ACTIVATE:
      stepper_reset(s); h->node_switch_on = 0; h->last_stamp = 0; h->stale = h->lost = 0; h->last_rx_mono = 0;
      h->active = A_K0; h->commanding = 1; break;
    case OP_RESET: stepper_reset(s); h->node_switch_on = 0; push_event(h, EV_RESET, 0, 0, 0, 0, 0, 0, 0, 0); break;
    case OP_COIL_OFF: { int64_t t = real_ns(); publish_command(h, t / NS, t % NS, h->lost_current_A); h->active = A_SAFE; break; }
    case OP_REFERENCE: h->reference_m = x; break;
    case OP_HOLD: if (o->ivalue > h->stall_n) h->stall_n = o->ivalue; break;
    case OP_SHIFT: h->stamp_shift_ns += o->ivalue; break;
    case OP_LOCKSTEP: h->lockstep = x != 0.0; break;
    case OP_REF_BEGIN: h->ref_n = 0; h->ref_i = 0; h->ref_next = NEVER; h->reference_m = 0.0; h->stamp_shift_ns = 0; break;
    case OP_REF_ADD: if (h->ref_n < MAX_REFS) { h->ref_stamps[h->ref_n] = o->ivalue; h->ref_values[h->ref_n++] = x; } break;
    case OP_REF_END: ref_schedule_next(h); break;
    case OP_THRESHOLD: s->threshold = x; s->jstep = jstep_of(s); break;
    case OP_ENERGY_TH: s->energy_threshold = x; break;
    case OP_PERSIST_TH: s->persistent_threshold = x; break;
    case OP_STEP_TH: s->step_given = x; break;
    case OP_RULE: s->rule = (int)x; break;
    case OP_OFF_RATIO: s->off_ratio = x; break;
    case OP_DWELL: s->dwell_s = x; break;
    case OP_PROBE: s->probe_s = x; break;
    case OP_MAX_DWELL: s->max_dwell_s = x; break;
    case OP_HOLD_S: s->hold_s = x; break;
    case OP_QUIET: s->quiet_s = x; break;
    case OP_SETTLE: s->settle_s = x; break;
    case OP_MODE: s->mode = (int)x; break;
    case OP_INIT: s->init = (int)x; break;
    case OP_RAMP_RATE: s->ramp_rate = x; break;
    case OP_SWITCH_RESET: switch_reset(s); break;
    default: break;
  }
}

static void apply_ops(gh_t *h) {
  if (!h->ops_pending) return;
  op_t local[MAX_OPS];
  pthread_mutex_lock(&h->mu);
  int n = h->ops_n;
  memcpy(local, h->ops, (size_t)n * sizeof(op_t));
  h->ops_n = 0; h->ops_pending = 0;
  pthread_mutex_unlock(&h->mu);
  for (int i = 0; i < n; i++) apply_op(h, &local[i]);
}

/* ------------------------------------------------------------------------------ the loop */
/* controller_node.node.ControllerNode._lateness */
static int64_t lateness(gh_t *h, int64_t sns, int64_t t_rx) {
  int64_t late = 0, last = h->last_stamp;
  if (last) {
    int64_t d = sns - last;
    if (d > MISSED_GAP_NS) { late = (d + TS_NS / 2) / TS_NS - 1; h->missed += late; }
    else if (d <= 0) h->out_of_order++;
  }
  if (sns > last) h->last_stamp = sns;
  if (t_rx - sns > LATE_STAMP_NS && (h->lockstep == 0 || (h->lockstep < 0 && h->st.k >= h->st.arm_k)))
    late += (t_rx - sns) / TS_NS;
  if (h->stall_n) { late += h->stall_n; h->stall_n = 0; }
  if (late) h->late_samples++;
  return late;
}

static void back(gh_t *h) {
  h->stale = 0;
  int was_lost = h->lost;
  if (h->lost) { h->lost = 0; stepper_reset(&h->st); h->node_switch_on = 0; h->last_stamp = 0; }
  push_event(h, EV_BACK, was_lost, 0, 0, 0, 0, 0, 0, 0);
}

static void watchdog(gh_t *h, int64_t now) {
  if (h->lost || !h->last_rx_mono || h->lockstep > 0) return;
  int64_t quiet = now - h->last_rx_mono;
  if (!h->stale && quiet > h->stale_ns) {
    h->stale = 1; h->stale_events++;
    push_event(h, EV_STALE, 0, 0, quiet * 1e-6, 0, 0, 0, 0, 0);
  }
  if (quiet > h->lost_timeout_ns) {
    h->lost = 1; h->lost_events++;
    int64_t t = real_ns();
    publish_command(h, t / NS, t % NS, h->lost_current_A);
    sync_active(h);
    push_event(h, EV_LOST, 0, 0, quiet * 1e-6, 0, 0, 0, 0, 0);
  }
}

/* Once per sample: controller_node.node.ControllerNode._on_gap */
static void on_gap(gh_t *h, const uint8_t *b, size_t len) {
  int64_t t_rx = real_ns(), p0 = mono_ns();
  h->last_rx_mono = p0;
  if (h->stale) back(h);
  int32_t sec = 0; uint32_t nsec = 0, fid = 0; float range = NAN;
  if (len >= 16) {
    memcpy(&sec, b + 4, 4); memcpy(&nsec, b + 8, 4); memcpy(&fid, b + 12, 4);
    size_t off = ((size_t)16 + fid + 1 + 3) & ~(size_t)3;
    if (fid < 256 && off + 16 <= len) memcpy(&range, b + off + 12, 4);
  }
  int64_t sns = (int64_t)sec * NS + nsec;
  if (sns == h->last_stamp) { rcl_publish_serialized_message(h->pub_cmd, &h->m_cmd, NULL); return; }
  int64_t late = lateness(h, sns, t_rx);
  if (late) hold_evidence(&h->st, late);
  int64_t rs = sns - h->stamp_shift_ns;
  while (rs >= h->ref_next) {  /* the schedule in sample-0 stamps (rare) */
    h->reference_m = h->ref_values[h->ref_i];
    push_event(h, EV_REFERENCE, 0, sns, h->reference_m, 0, 0, 0, 0, 0);
    h->ref_i++;
    ref_schedule_next(h);
  }
  int64_t pu = mono_ns();
  step(h, (double)range, h->reference_m);
  stepper_t *s = &h->st;
  int64_t p1 = mono_ns();
  publish_command(h, sec, nsec, s->current_A);
  int64_t p2 = mono_ns();
  memcpy(h->rbuf + 4, &s->residual_r, 8);
  rcl_publish_serialized_message(h->pub_r, &h->m_r, NULL);
  memcpy(h->fbuf + 4, &s->residual_f, 8);
  rcl_publish_serialized_message(h->pub_f, &h->m_f, NULL);
  h->swbuf[4] = (uint8_t)(s->switch_on != 0);
  rcl_publish_serialized_message(h->pub_sw, &h->m_sw, NULL);
  int64_t p3 = mono_ns();
  if (h->tr_stamps && h->tr_n < h->tr_cap) {
    int64_t i = h->tr_n++;
    h->tr_keys[i] = 0; h->tr_stamps[i] = sns;
    double *row = h->tr_values + 4 * i;
    row[0] = s->residual_r; row[1] = s->residual_f; row[2] = s->switch_on ? 1.0 : 0.0; row[3] = s->current_A;
  }
  if (s->switch_on != h->node_switch_on) {
    h->node_switch_on = s->switch_on; h->switches++; h->last_switch_stamp_ns = sns;
    push_event(h, EV_SWITCH, s->switch_on, sns, (double)s->k * s->dt, s->last_abs_r, s->threshold,
               s->last_energy, s->energy_threshold, (double)s->last_cause);
  }
  sync_active(h);
  int64_t i = h->ring_n % RING;
  h->lat[i] = t_rx - sns; h->step_ns[i] = p1 - pu; h->cb[i] = p2 - p0; h->ring_n++;
  if (h->pr_stamp && h->received < h->pr_cap) {
    int64_t j = h->received;
    if (!h->stamp_base) h->stamp_base = sns;
    h->pr_stamp[j] = (double)(sns - h->stamp_base); h->pr_rx[j] = (double)(t_rx - sns);
    h->pr_unpack[j] = (double)(pu - p0); h->pr_step[j] = (double)(p1 - pu);
    h->pr_pub[j] = (double)(p2 - p1); h->pr_mon[j] = (double)(p3 - p2);
  }
  h->received++;
}

/* The loop: until OP_STOP. Returns 0, or a negative rcl error. */
int gh_run(gh_t *h) {
  if (!h->rcl_ready) return -1;
  int64_t half_stale = h->stale_ns / 2, overslept = half_stale + h->stale_ns;
  /* the loop's last wake-up: a wake-up more than `overslept` after it means this process did not
     run (frozen in the wait, or in the sample before it): silence it slept through is not the peer's */
  int64_t t_woke = mono_ns();
  while (!h->stop) {
    rcl_wait_set_clear(&h->ws);
    rcl_wait_set_add_subscription(&h->ws, h->sub, NULL);
    rcl_wait_set_add_guard_condition(&h->ws, &h->gc, NULL);
    rcl_ret_t ret = rcl_wait(&h->ws, half_stale);
    if (ret != RCL_RET_OK && ret != RCL_RET_TIMEOUT) {
      rcutils_reset_error();
      if (!rcl_context_is_valid(h->ctx)) return -3;  /* rclpy shut down under us */
      struct timespec d = {0, 1000000};
      nanosleep(&d, NULL);  /* never a hot spin on a failing wait */
    }
    int64_t t_prev = t_woke;
    t_woke = mono_ns();
    int stalled = t_woke - t_prev > overslept;
    apply_ops(h);
    if (h->stop) break;
    int got = 0;
    for (;;) {
      rmw_message_info_t info;
      if (rcl_take_serialized_message(h->sub, &h->rx, &info, NULL) != RCL_RET_OK) { rcutils_reset_error(); break; }
      got = 1;
      if (h->commanding && h->configured) on_gap(h, h->rx.buffer, h->rx.buffer_length);
    }
    if (h->commanding && h->configured) {
      /* also when a sample was waiting (sent just before the freeze): the loop still did not run */
      if (stalled && h->last_rx_mono) { if (!got) h->last_rx_mono = t_woke; h->own_stalls++; }
      if (!got) watchdog(h, t_woke);
    }
  }
  return 0;
}

/* ------------------------------------------------------------------------------ the Python side */
gh_t *gh_new(void) {
  gh_t *h = calloc(1, sizeof *h);
  if (!h) return NULL;
  pthread_mutexattr_t ma; pthread_mutexattr_init(&ma);
  pthread_mutexattr_setprotocol(&ma, PTHREAD_PRIO_INHERIT);
  pthread_mutex_init(&h->mu, &ma);
  pthread_cond_init(&h->cv, NULL);
  h->ref_next = NEVER; h->active = A_K0; h->lockstep = -1;
  return h;
}

void gh_free(gh_t *h) {
  if (!h) return;
  if (h->rcl_ready) {
    rcl_wait_set_fini(&h->ws); rcl_guard_condition_fini(&h->gc);
    rmw_serialized_message_fini(&h->rx);
  }
  free(h);
}

void gh_set_dgemv(gh_t *h, void *fn) { h->dgemv = (dgemv_fn)fn; }

/* The stepper's matrices and constants; only while not commanding. Returns 0, or -1 (too large). */
int gh_load(gh_t *h, int n, const double *cout, const double *phi, const double *xo_seed, const int64_t *ints,
            const double *dbl) {
  if (n <= 0 || n > MAX_N) return -1;
  stepper_t *s = &h->st;
  s->n = n; s->m = n + 3;
  memcpy(s->Cout, cout, sizeof(double) * 4 * (size_t)s->m);
  memcpy(s->Phi, phi, sizeof(double) * (size_t)n * (size_t)s->m);
  /* ints: iy ir iu so0 so1 sq0 sq1 skoq1 gate_n hold_n hold_max_n open_n arm_k */
  s->iy = (int)ints[0]; s->ir = (int)ints[1]; s->iu = (int)ints[2]; s->so0 = (int)ints[3]; s->so1 = (int)ints[4];
  s->sq0 = (int)ints[5]; s->sq1 = (int)ints[6]; s->skoq1 = (int)ints[7]; s->gate_n = ints[8]; s->hold_n = ints[9];
  s->hold_max_n = ints[10]; s->open_n = ints[11]; s->arm_k = ints[12];
  memcpy(s->xo_seed, xo_seed, sizeof(double) * (size_t)(s->so1 - s->so0));
  /* dbl: dt gap_lo gap_hi gap_op current_op u_lo u_hi a_e a_s clip_s gate_step_m qd */
  s->dt = dbl[0]; s->gap_lo = dbl[1]; s->gap_hi = dbl[2]; s->gap_op = dbl[3]; s->current_op = dbl[4];
  s->u_lo = dbl[5]; s->u_hi = dbl[6]; s->a_e = dbl[7]; s->a_s = dbl[8]; s->clip_s = dbl[9];
  s->gate_step_m = dbl[10]; s->qd = dbl[11];
  s->step_given = NAN;
  h->configured = 1;
  return 0;
}

void gh_unload(gh_t *h) { h->configured = 0; }

/* Endpoints (rclpy's own handles), timeouts and the CDR templates; 0, or an rcl error. */
int gh_attach(gh_t *h, void *ctx, void *sub, void *pub_cmd, void *pub_r, void *pub_f, void *pub_sw,
              const uint8_t *cmd, int cmd_len, int off_effort, const uint8_t *f64, int f64_len,
              const uint8_t *b, int b_len, int64_t stale_ns, int64_t lost_ns, double lost_current_A) {
  if (cmd_len > (int)sizeof h->cmd || f64_len > (int)sizeof h->rbuf || b_len > (int)sizeof h->swbuf) return -1;
  h->ctx = ctx; h->sub = sub; h->pub_cmd = pub_cmd; h->pub_r = pub_r; h->pub_f = pub_f; h->pub_sw = pub_sw;
  memcpy(h->cmd, cmd, (size_t)cmd_len); h->cmd_len = (size_t)cmd_len; h->off_effort = off_effort;
  memcpy(h->rbuf, f64, (size_t)f64_len); memcpy(h->fbuf, f64, (size_t)f64_len); h->r_len = h->f_len = (size_t)f64_len;
  memcpy(h->swbuf, b, (size_t)b_len); h->sw_len = (size_t)b_len;
  rcl_allocator_t al = rcl_get_default_allocator();
  rcl_serialized_message_t *ms[4] = {&h->m_cmd, &h->m_r, &h->m_f, &h->m_sw};
  uint8_t *bufs[4] = {h->cmd, h->rbuf, h->fbuf, h->swbuf};
  size_t lens[4] = {h->cmd_len, h->r_len, h->f_len, h->sw_len};
  for (int i = 0; i < 4; i++) {
    ms[i]->buffer = bufs[i]; ms[i]->buffer_length = lens[i]; ms[i]->buffer_capacity = lens[i]; ms[i]->allocator = al;
  }
  h->stale_ns = stale_ns; h->lost_timeout_ns = lost_ns; h->lost_current_A = lost_current_A;
  h->rx = rmw_get_zero_initialized_serialized_message();
  if (rmw_serialized_message_init(&h->rx, 1024, &al) != RMW_RET_OK) return -2;
  h->ws = rcl_get_zero_initialized_wait_set();
  rcl_ret_t r = rcl_wait_set_init(&h->ws, 1, 1, 0, 0, 0, 0, h->ctx, al);
  if (r != RCL_RET_OK) { rcutils_reset_error(); return (int)r; }
  h->gc = rcl_get_zero_initialized_guard_condition();
  r = rcl_guard_condition_init(&h->gc, h->ctx, rcl_guard_condition_get_default_options());
  if (r != RCL_RET_OK) { rcutils_reset_error(); return (int)r; }
  h->rcl_ready = 1;
  return 0;
}

void gh_set_probes(gh_t *h, double *stamp, double *rx, double *unpack, double *stp, double *pub, double *mon, int64_t cap) {
  h->pr_stamp = stamp; h->pr_rx = rx; h->pr_unpack = unpack; h->pr_step = stp; h->pr_pub = pub; h->pr_mon = mon; h->pr_cap = cap;
}

void gh_set_trace(gh_t *h, int64_t *stamps, int64_t *keys, double *values, int64_t cap) {
  h->tr_stamps = stamps; h->tr_keys = keys; h->tr_values = values; h->tr_cap = cap;
}

/* Python thread: queue ops (one group: applied together before the next sample) and wake the loop. */
int gh_post(gh_t *h, int n, const int *codes, const double *values, const int64_t *ivalues) {
  pthread_mutex_lock(&h->mu);
  if (h->ops_n + n > MAX_OPS) { pthread_mutex_unlock(&h->mu); return -1; }
  for (int i = 0; i < n; i++) {
    op_t *o = &h->ops[h->ops_n++];
    o->code = codes[i]; o->value = values[i]; o->ivalue = ivalues[i];
  }
  h->ops_pending = 1;
  pthread_mutex_unlock(&h->mu);
  if (h->rcl_ready) rcl_trigger_guard_condition(&h->gc);
  return 0;
}

/* Python thread (GIL released): the next event, waiting up to timeout_ms; 1 if one, else 0. */
int gh_wait_event(gh_t *h, int *kind, int *code, int64_t *stamp, double *d, int timeout_ms) {
  struct timespec dl; clock_gettime(CLOCK_REALTIME, &dl);
  dl.tv_sec += timeout_ms / 1000; dl.tv_nsec += (long)(timeout_ms % 1000) * 1000000L;
  if (dl.tv_nsec >= NS) { dl.tv_sec++; dl.tv_nsec -= NS; }
  pthread_mutex_lock(&h->mu);
  while (h->ev_n == 0) {
    if (pthread_cond_timedwait(&h->cv, &h->mu, &dl) != 0) break;
  }
  int got = 0;
  if (h->ev_n) {
    event_t *x = &h->ev[h->ev_head];
    *kind = x->kind; *code = x->code; *stamp = x->stamp; memcpy(d, x->d, sizeof x->d);
    h->ev_head = (h->ev_head + 1) % MAX_EVENTS; h->ev_n--; got = 1;
  }
  pthread_mutex_unlock(&h->mu);
  return got;
}

/* Python thread: wake gh_wait_event (shutdown). */
void gh_wake_events(gh_t *h) { pthread_mutex_lock(&h->mu); pthread_cond_broadcast(&h->cv); pthread_mutex_unlock(&h->mu); }

/* Counters for /diagnostics, in the order of GH_STATS (torn-free on 64-bit: aligned stores). */
static const char GH_STATS[] =
    "received,missed,out_of_order,stale_events,lost_events,late_samples,own_stalls,switches,"
    "last_switch_stamp_ns,stale,lost,switch_on,k,q_gain,energy,slow,bad_measurements,saturated,"
    "evidence_holds,held_samples,last_cause,last_abs_r,last_energy,last_t_s,threshold,energy_threshold,"
    "persistent_threshold,mode,rule,reference_m,events_dropped,trace_rows,stamp_base,current_A";

const char *gh_stat_names(void) { return GH_STATS; }

int gh_stats(gh_t *h, double *o) {
  stepper_t *s = &h->st;
  double v[] = {(double)h->received, (double)h->missed, (double)h->out_of_order, (double)h->stale_events,
                (double)h->lost_events, (double)h->late_samples, (double)h->own_stalls, (double)h->switches,
                (double)h->last_switch_stamp_ns, h->stale, h->lost, h->node_switch_on, (double)s->k, s->q_gain,
                s->energy, s->slow, (double)s->bad_measurements, (double)s->saturated, (double)s->evidence_holds,
                (double)s->held_samples, s->last_cause, s->last_abs_r, s->last_energy, s->last_t_s, s->threshold,
                s->energy_threshold, s->persistent_threshold, s->mode, s->rule, h->reference_m,
                (double)h->ev_dropped, (double)h->tr_n, (double)h->stamp_base, s->current_A};
  int n = (int)(sizeof v / sizeof v[0]);
  memcpy(o, v, sizeof v);
  return n;
}

/* Diagnostics rings: the values (ns) of ring `which` (0 latency, 1 step, 2 take -> published)
 * written since the previous call, at most RING; returns how many. */
int gh_ring_since(gh_t *h, int which, int64_t *out) {
  int64_t *a = which == 0 ? h->lat : which == 1 ? h->step_ns : h->cb;
  int64_t n = h->ring_n, m = n - h->seen[which];
  if (m > RING) m = RING;
  for (int64_t j = 0; j < m; j++) out[j] = a[(n - m + j) % RING];
  h->seen[which] = n;
  return (int)m;
}

/* Offline (tests): the stepper alone, as GimcStepper.step / hold_evidence / reset. */
int gh_step(gh_t *h, double gap, double ref, double *res) {
  int ok = step(h, gap, ref);
  stepper_t *s = &h->st;
  res[0] = s->current_A; res[1] = s->residual_f; res[2] = s->residual_r; res[3] = s->res_energy;
  res[4] = s->res_slow; res[5] = s->gated; res[6] = s->held; res[7] = s->switch_on; res[8] = s->valid;
  res[9] = s->q_gain; res[10] = s->last_cause;
  return ok;
}

void gh_hold_evidence(gh_t *h, int64_t n) { hold_evidence(&h->st, n); }
void gh_apply_ops(gh_t *h) { apply_ops(h); }
void gh_reset(gh_t *h) { stepper_reset(&h->st); }
