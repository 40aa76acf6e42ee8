/* The maglev simulator's C state (simstep.c), shared with plantio.c's sample loop, which reads
 * the state and calls ms_advance and ms_command through pointers. */
#ifndef GIMC_SIMSTEP_H
#define GIMC_SIMSTEP_H
#include <math.h>
#include <stdint.h>

#define QUEUE_LEN 1024 /* simulator.QUEUE_LEN */
#define MAX_EVENTS 64  /* contact events between two drains (a sample has 10 substeps) */
enum { FREE = 0, TOUCH = 1, DROP = 2 };
enum { EV_TOUCH = 1, EV_DROP = 2, EV_RELEASE = 3 };

/* The state (a ctypes Structure on the Python side: sim_native._State, same field order). */
typedef struct {
  double gap_m, vel_m_s, current_A;
  int64_t substep, contact, saturated;
  double h, x0, lo, hi, cmin, cmax, g;               /* constants, set once */
  double delay_s;                                    /* the injected delay (a fault: set at run time) */
  int64_t q_head, q_n;
  int64_t n_events, lost_events;
  int64_t ev_kind[MAX_EVENTS], ev_substep[MAX_EVENTS];
  double ev_gap[MAX_EVENTS];
  int64_t q_at[QUEUE_LEN];
  double q_val[QUEUE_LEN];
} ms_t;

void ms_advance(ms_t *s, int64_t n, double k_m, double g0);
void ms_command(ms_t *s, double current, double latency_s);
#endif
