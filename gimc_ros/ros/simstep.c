/* The maglev simulator's sample step in C (issue 10: the plant's CPU): MaglevSimulator.advance,
 * .command, the command queue and the stops of gimc_ros/sim/simulator.py, operation for
 * operation, so the trajectory is bit-identical to the Python (checked when the library loads,
 * gimc_ros/ros/sim_native.py, and by tests/test_native_sim.py). Built with -ffp-contract=off;
 * (x + x0)^2 goes through libm's pow, as Python's ** does. Pure C: no rcl, no allocation, no
 * logging; the faults' parameters stay Python (the sensor is plantio.c's pio_measure, which
 * with pio_run calls ms_advance through a pointer: simstep.h). */
#include "simstep.h"

/* through a pointer: gcc would fold pow(x, 2.0) into x * x, which differs from libm's pow in
 * about 1 case in 1200 */
static double (*volatile pow_fn)(double, double) = pow;

static void event(ms_t *s, int64_t kind, double x) {
  if (s->n_events == MAX_EVENTS) { s->lost_events++; return; }
  s->ev_kind[s->n_events] = kind; s->ev_substep[s->n_events] = s->substep; s->ev_gap[s->n_events] = x;
  s->n_events++;
}

/* MaglevSimulator._apply_due */
static void apply_due(ms_t *s) {
  while (s->q_n && s->q_at[s->q_head] <= s->substep) {
    double i = s->q_val[s->q_head];
    s->q_head = (s->q_head + 1) % QUEUE_LEN;
    s->q_n--;
    if (!(i >= s->cmin)) { i = s->cmin; s->saturated++; }  /* also NaN */
    else if (i > s->cmax) { i = s->cmax; s->saturated++; }
    s->current_A = i;
  }
}

/* MaglevSimulator._limit */
static void limit(ms_t *s, double x, double v, double a) {
  if (x <= s->lo) {
    x = s->lo; v = 0.0;
    if (s->contact != TOUCH) { s->contact = TOUCH; event(s, EV_TOUCH, x); }
  } else if (x >= s->hi) {
    x = s->hi; v = 0.0;
    if (s->contact != DROP) { s->contact = DROP; event(s, EV_DROP, x); }
  } else if (s->contact != FREE) {
    s->contact = FREE; event(s, EV_RELEASE, x);
  }
  if ((s->contact == TOUCH && a > 0) || (s->contact == DROP && a < 0))
    x = x + (s->contact == TOUCH ? 1e-9 : -1e-9);
  s->gap_m = x; s->vel_m_s = v;
}

/* Once per sample: MaglevSimulator.advance; k_m = coil_gain k / m and g0 = g + F_d / m come
 * from the caller (computed there as the Python computes them). */
void ms_advance(ms_t *s, int64_t n, double k_m, double g0) {
  const double h = s->h, x0 = s->x0;
  for (int64_t j = 0; j < n; j++) {
    apply_due(s);
    double i2 = s->current_A * s->current_A;
    double x = s->gap_m, v = s->vel_m_s;
    double a1 = g0 - k_m * i2 / pow_fn(x + x0, 2.0);
    double x2 = x + 0.5 * h * v;
    double v2 = v + 0.5 * h * a1;
    double a2 = g0 - k_m * i2 / pow_fn(x2 + x0, 2.0);
    double x3 = x + 0.5 * h * v2;
    double v3 = v + 0.5 * h * a2;
    double a3 = g0 - k_m * i2 / pow_fn(x3 + x0, 2.0);
    double x4 = x + h * v3;
    double v4 = v + h * a3;
    double a4 = g0 - k_m * i2 / pow_fn(x4 + x0, 2.0);
    double xn = x + h / 6.0 * (v + 2 * v2 + 2 * v3 + v4);
    double vn = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4);
    s->substep++;
    limit(s, xn, vn, a4);
  }
}

/* Once per command: MaglevSimulator.command (also called from plantio.c, through a pointer, as
 * each command is taken) */
void ms_command(ms_t *s, double current, double latency_s) {
  int64_t at = s->substep + (int64_t)nearbyint((latency_s + s->delay_s) / s->h);
  while (s->q_n && s->q_at[(s->q_head + s->q_n - 1) % QUEUE_LEN] >= at) s->q_n--;
  if (s->q_n == QUEUE_LEN) { s->q_head = (s->q_head + 1) % QUEUE_LEN; s->q_n--; }
  int64_t j = (s->q_head + s->q_n) % QUEUE_LEN;
  s->q_at[j] = at; s->q_val[j] = current;
  s->q_n++;
}

int64_t ms_size(void) { return (int64_t)sizeof(ms_t); }
