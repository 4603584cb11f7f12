/* The closed loop in C alone: plant step + estimator step + controller step of generated/<model>/, for a
 * scenario that Python has written into loop_data.h / loop_data.c (`runtime/loop_data.py`), or set in them (the
 * in-process library). The controller step is LOOP_CONTROLLER of loop_data.h: controller_step (pseudoinverse)
 * or controller_qp_step (bounded QP); both take the same inputs and give the same outputs but for the size of
 * their diagnostics (LOOP_CTL_DIAG).
 *
 * The estimator is LOOP_ESTIMATOR: estimator_step (the information law on the reduced form) or concurrent_step
 * (concurrent learning or the gradient law on the derivative form; LOOP_CONCURRENT is 1).
 *
 * With LOOP_TORQUE 1 (the torque drive) the controller's accelerations become joint torques between the
 * controller and the plant step: the generated drive_model chooses the model, h_control once every parameter's
 * h_sigma (the estimator's diagnostics at LOOP_EST_SIGMA; NaN for the concurrent step: no covariance) is within
 * loop_drive_confidence of its scale, else h_prior (h_control of the initial state, before any data); the
 * generated torque_drive at the last accepted sample with that model gives the computed torque tau_cmd, and
 * tau_applied, clipped at loop_effort; plant_step_torque advances the plant under tau_applied. Before any sample
 * was accepted both torques are zero. The rows then carry both after the
 * estimator's diagnostics.
 *
 * Step k, as runtime/simulation.py runs it: the sensors sample the state (LOOP_NOISE 0: the state itself; 1: the
 * generated sensor_sample on the sample's errors, which loop_input() reads from the file that Python wrote, the
 * very errors the default engine draws); with LOOP_FAULTS the step's fault code comes first in that input, and the
 * generated sensor_fault applies it (dropout, stale, NaN, outlier); the generated sample_screen gives its verdict
 * against the last accepted sample (-1 usable, else the REJECTION_REASONS index); the information law screens
 * and updates with a usable sample before the controller step (whose outlier verdict it gives: without a usable
 * sample the controller holds); the controller step commands the joints with the estimate of before this
 * sample; with LOOP_FAULTS the generated actuator_faults saturate that command and hold a locked joint; the plant
 * advances by one RK4 step under the applied command; the concurrent step updates with the sample and the
 * plant's accelerations over the step (the information law's update is committed then too). A step that gets
 * no usable sample keeps the last one it took, as the stepwise loop's steps keep their inputs. Each row written
 * is (k, truth qb theta nu, the sample qb theta nu, h, L, h_control, then ddtheta, dnu, controller and estimator
 * diagnostics of step k, the applied accelerations and the screen's verdict, with LOOP_CLOCKS the seconds its controller,
 * estimator and plant steps took, and with LOOP_USED_ROWS the identification rows (A, then b) the estimator used,
 * NaN when it used none; the final row has NaN there), through loop_output()
 * (loop_host.c: binary on stdout; loop_target.c: semihosting hex; loop_library.c: the caller's buffer).
 *
 * loop_begin() sets the initial state and loop_rows(count) runs the next rows, so a caller can run a scenario a
 * piece at a time (loop_library.c); main() runs them all.
 *
 * An estimator update that fails (its normal matrix not positive definite: single precision) drops the sample
 * and keeps the estimate; its diagnostics row says so and the loop goes on.
 *
 * No heap: every buffer is static, sized from the header's SZ macros and loop_data.h. */
#include <math.h>

#include "loop_data.h"

#define CAT2(a, b) a##_##b
#define CAT(a, b) CAT2(a, b)
#define FN(name) CAT(LOOP_MODEL, name)
#define CONTROLLER FN(LOOP_CONTROLLER)
#define ESTIMATOR FN(LOOP_ESTIMATOR)
#define MAX2(a, b) ((a) > (b) ? (a) : (b))
#if LOOP_TORQUE
#define PLANT FN(plant_step_torque)
#define DRIVE_W MAX2(MAX2(FN(torque_drive_SZ_W), FN(plant_step_torque_SZ_W)), FN(drive_model_SZ_W))
#define DRIVE_IW MAX2(MAX2(FN(torque_drive_SZ_IW), FN(plant_step_torque_SZ_IW)), FN(drive_model_SZ_IW))
#else
#define PLANT FN(plant_step)
#define DRIVE_W FN(plant_step_SZ_W)
#define DRIVE_IW FN(plant_step_SZ_IW)
#endif
#define SCREEN_W MAX2(MAX2(FN(sample_screen_SZ_W), FN(sensor_fault_SZ_W)), FN(actuator_faults_SZ_W))
#define SCREEN_IW MAX2(MAX2(FN(sample_screen_SZ_IW), FN(sensor_fault_SZ_IW)), FN(actuator_faults_SZ_IW))
#define WORK_W MAX2(MAX2(MAX2(MAX2(DRIVE_W, CAT(ESTIMATOR, SZ_W)), CAT(CONTROLLER, SZ_W)), FN(sensor_sample_SZ_W)), SCREEN_W)
#define WORK_IW MAX2(MAX2(MAX2(MAX2(DRIVE_IW, CAT(ESTIMATOR, SZ_IW)), CAT(CONTROLLER, SZ_IW)), FN(sensor_sample_SZ_IW)), \
                     SCREEN_IW)
#define WIDTH (13 + 2 * LOOP_N)     /* a sample (qb, theta, nu) */

#if LOOP_CLOCKS
double loop_clock(void);        /* seconds, monotonic (loop_library.c) */
static casadi_real clocks[3];   /* the step's controller, estimator and plant step, in seconds */
#define TIMED(part, call) do { double start_ = loop_clock(); call; clocks[part] = (casadi_real)(loop_clock() - start_); } while (0)
#else
#define TIMED(part, call) call
#endif

void loop_output(const casadi_real *row, int count);
void loop_finish(int status);
int loop_input(casadi_real *values, int count);     /* the next `count` sensor errors; how many were read */

static casadi_real w[WORK_W + 1];
static casadi_int iw[WORK_IW + 1];

static casadi_real qb[7], theta[LOOP_N], nu[6 + LOOP_N];
/* the estimator's state and the next one. The concurrent step runs in place (the generated C allows it: its
 * 2,640-value state, the history stack, is then neither copied nor held twice), so both are one buffer; the
 * information law's step writes the next state apart, and the two buffers swap roles at each commit. */
#if LOOP_CONCURRENT
static casadi_real est_a[LOOP_EST_STATE], *est_state = est_a, *est_next = est_a;
#else
static casadi_real est_a[LOOP_EST_STATE], est_b[LOOP_EST_STATE], *est_state = est_a, *est_next = est_b;
#endif
static casadi_real est_diag[LOOP_EST_DIAG];
static casadi_real ctl_state[LOOP_CTL_STATE], ctl_next[LOOP_CTL_STATE], ctl_diag[LOOP_CTL_DIAG];
static casadi_real h[10], h_control[10], h_next[10], h_control_next[10], L[3], L_next[3];
static casadi_real A[6 * 13], b[6], Hbmo[3 * LOOP_N], task_b[3], bound[LOOP_N];   /* A, b: the rows used */
static casadi_real ddtheta[LOOP_N], qb_next[7], theta_next[LOOP_N], nu_next[6 + LOOP_N], dnu[6 + LOOP_N];
static casadi_real sample[WIDTH], sample_t;       /* this step's sample and its time stamp */
/* the screen: the last accepted sample; what the estimator and the controller step on (the last sample each
 * took: a step without one ignores it, and is given what the stepwise loop gives it); the verdict, -1 usable */
static casadi_real accepted_t, accepted_s[WIDTH], has_accepted, est_in[WIDTH], est_t, est_dnu[6 + LOOP_N];
static casadi_real ctl_in[WIDTH], reason, applied[LOOP_N];
#if LOOP_FAULTS
static casadi_real fault, previous_t, previous[WIDTH], has_previous, faulty[WIDTH];   /* the sensor fault */
#endif
#if LOOP_NOISE
static casadi_real errors[LOOP_SENSOR_ERRORS], encoder[LOOP_N], encoder_next[LOOP_N];
#endif
#if LOOP_TORQUE
static casadi_real tau_cmd[LOOP_N], tau_applied[LOOP_N];
static casadi_real accepted[WIDTH];   /* the last sample the controller took */
static casadi_real h_prior[10], h_sigma[10], h_drive[10], drive_confident;   /* drive_model's inputs, outputs */
static int any_accepted;
#endif
static casadi_real row[LOOP_ROW];
#if LOOP_TORQUE
#define DRIVE(usable) drive(usable)
#else
#define DRIVE(usable) (void)0
#endif

static void copy(casadi_real *to, const casadi_real *from, int count) {
  int i;
  for (i = 0; i < count; ++i) to[i] = from[i];
}

static int put(int at, const casadi_real *values, int count) {
  copy(row + at, values, count);
  return at + count;
}

static int put_nan(int at, int count) {
  int i;
  for (i = 0; i < count; ++i) row[at + i] = (casadi_real)NAN;
  return at + count;
}

/* The estimator step on the sample (qb, theta, nu) of time t, `usable` or not; its outputs wait in the *_next
 * buffers until committed. The information law also takes the joint accelerations commanded at the step before
 * (ddtheta, before the controller step overwrites it), the concurrent step the plant's accelerations dnu over the
 * step. */
static void estimator(casadi_real t, casadi_real usable) {
  const casadi_real *arg[CAT(ESTIMATOR, SZ_ARG)];
  casadi_real *res[CAT(ESTIMATOR, SZ_RES)];
  if (usable > 0) {
    copy(est_in, sample, WIDTH);
    est_t = sample_t;
#if LOOP_CONCURRENT
    copy(est_dnu, dnu, 6 + LOOP_N);
#endif
  }
#if LOOP_CONCURRENT
  (void)t;
  arg[0] = est_state; arg[1] = &est_t; arg[2] = est_in; arg[3] = est_in + 7; arg[4] = est_in + 7 + LOOP_N;
  arg[5] = est_dnu; arg[6] = &usable; arg[7] = loop_est_p;
  res[0] = est_next; res[1] = h_next; res[2] = h_control_next; res[3] = est_diag; res[4] = b; res[5] = A;
#else
  (void)t;
  arg[0] = est_state; arg[1] = est_in; arg[2] = est_in + 7; arg[3] = est_in + 7 + LOOP_N; arg[4] = &usable;
  arg[5] = ddtheta;
  arg[6] = loop_est_p;     /* ddtheta: the last step's command (the encoder window's input) */
  res[0] = est_next; res[1] = h_next; res[2] = h_control_next; res[3] = L_next; res[4] = est_diag;
  res[5] = A; res[6] = b;
#endif
  ESTIMATOR(arg, res, iw, w, 0);
}

/* The controller step on the sample; not `usable`, it holds (and ignores the sample's values). */
static void controller(casadi_real t, casadi_real usable) {
  const casadi_real *arg[CAT(CONTROLLER, SZ_ARG)];
  casadi_real *res[CAT(CONTROLLER, SZ_RES)];
  if (usable > 0) copy(ctl_in, sample, WIDTH);
  arg[0] = ctl_state; arg[1] = &t; arg[2] = ctl_in; arg[3] = ctl_in + 7; arg[4] = ctl_in + 7 + LOOP_N; arg[5] = h_control;
  arg[6] = &usable; arg[7] = loop_ctl_p;
  res[0] = ctl_next; res[1] = ddtheta; res[2] = ctl_diag; res[3] = Hbmo; res[4] = task_b; res[5] = bound;
  CONTROLLER(arg, res, iw, w, 0);
  copy(ctl_state, ctl_next, LOOP_CTL_STATE);
}

#if LOOP_FAULTS
static void inject(casadi_real t);
#endif

/* The sensors' sample of the true state (qb, theta, nu) at time t into `sample` (with LOOP_FAULTS, this step's fault
 * code read first, then applied); 0 when the sensor inputs ran out. */
static int measure(casadi_real t) {
#if LOOP_NOISE
  const casadi_real *arg[FN(sensor_sample_SZ_ARG)];
  casadi_real *res[FN(sensor_sample_SZ_RES)];
#endif
#if LOOP_FAULTS
  if (loop_input(&fault, 1) != 1) return 0;
#endif
#if LOOP_NOISE
  if (loop_input(errors, LOOP_SENSOR_ERRORS) != LOOP_SENSOR_ERRORS) return 0;
  arg[0] = qb; arg[1] = theta; arg[2] = nu; arg[3] = errors; arg[4] = encoder; arg[5] = loop_sensor_p;
  res[0] = sample; res[1] = encoder_next;
  FN(sensor_sample)(arg, res, iw, w, 0);
  copy(encoder, encoder_next, LOOP_N);
#else
  copy(sample, qb, 7); copy(sample + 7, theta, LOOP_N); copy(sample + 7 + LOOP_N, nu, 6 + LOOP_N);
#endif
  sample_t = t;
#if LOOP_FAULTS
  inject(t);
#endif
  return 1;
}

#if LOOP_FAULTS
/* The sensor fault of this step (`fault`, read before the errors) on the sample of time t: sensor_fault gives the
 * sample and its time stamp; a sample that is neither a dropout nor stale is the one a later stale one repeats. */
static void inject(casadi_real t) {
  const casadi_real *arg[FN(sensor_fault_SZ_ARG)];
  casadi_real *res[FN(sensor_fault_SZ_RES)];
  arg[0] = &t; arg[1] = sample; arg[2] = &previous_t; arg[3] = previous; arg[4] = &has_previous; arg[5] = &fault;
  arg[6] = loop_fault_p;
  res[0] = &sample_t; res[1] = faulty;
  FN(sensor_fault)(arg, res, iw, w, 0);
  copy(sample, faulty, WIDTH);
  if (fault != LOOP_FAULT_DROPOUT && fault != LOOP_FAULT_STALE) {
    copy(previous, sample, WIDTH);
    previous_t = t;
    has_previous = 1;
  }
}
#endif

/* sample_screen's verdict on this step's sample (present unless a dropout) against the last accepted one. */
static void screen(void) {
  const casadi_real *arg[FN(sample_screen_SZ_ARG)];
  casadi_real *res[FN(sample_screen_SZ_RES)];
#if LOOP_FAULTS
  casadi_real present = fault == LOOP_FAULT_DROPOUT ? 0 : 1;
#else
  casadi_real present = 1;
#endif
  arg[0] = &sample_t; arg[1] = sample; arg[2] = &present; arg[3] = &accepted_t; arg[4] = accepted_s;
  arg[5] = &has_accepted; arg[6] = loop_screen_p;
  res[0] = &reason;
  FN(sample_screen)(arg, res, iw, w, 0);
}

/* The accelerations the joints get: actuator_faults of the command (saturation, a locked joint), or the command. */
static void actuate(casadi_real t) {
#if LOOP_FAULTS
  const casadi_real *arg[FN(actuator_faults_SZ_ARG)];
  casadi_real *res[FN(actuator_faults_SZ_RES)];
  arg[0] = &t; arg[1] = ddtheta; arg[2] = nu + 6; arg[3] = loop_fault_p;
  res[0] = applied;
  FN(actuator_faults)(arg, res, iw, w, 0);
#else
  (void)t;
  copy(applied, ddtheta, LOOP_N);
#endif
}

#if LOOP_TORQUE
/* The torque drive: the sample `usable` becomes the last accepted one; the computed torque for ddtheta at the last
 * accepted sample with drive_model's choice of h_control or h_prior, and that torque clipped at the effort limits
 * (zero torques before any). */
static void drive(casadi_real usable) {
  const casadi_real *arg[MAX2(FN(torque_drive_SZ_ARG), FN(drive_model_SZ_ARG))];
  casadi_real *res[MAX2(FN(torque_drive_SZ_RES), FN(drive_model_SZ_RES))];
  int i;
  if (usable > 0) {
    copy(accepted, sample, WIDTH);
    any_accepted = 1;
  }
  if (!any_accepted) {
    for (i = 0; i < LOOP_N; ++i) tau_cmd[i] = tau_applied[i] = 0;
    return;
  }
  arg[0] = h_control; arg[1] = h_sigma; arg[2] = h_prior; arg[3] = loop_drive_confidence;
  res[0] = h_drive; res[1] = &drive_confident;
  FN(drive_model)(arg, res, iw, w, 0);
  arg[0] = accepted; arg[1] = accepted + 7; arg[2] = accepted + 7 + LOOP_N; arg[3] = applied; arg[4] = h_drive;
  arg[5] = loop_effort;
  res[0] = tau_cmd; res[1] = tau_applied;
  FN(torque_drive)(arg, res, iw, w, 0);
}
#endif

/* One plant step under the command: the applied accelerations, or with the torque drive tau_applied. */
static void plant(void) {
  const casadi_real *arg[FN(plant_step_SZ_ARG)];
  casadi_real *res[FN(plant_step_SZ_RES)];
  arg[0] = qb; arg[1] = theta; arg[2] = nu; arg[4] = loop_h_true; arg[5] = &loop_dt;
#if LOOP_TORQUE
  arg[3] = tau_applied;
#else
  arg[3] = applied;
#endif
  res[0] = qb_next; res[1] = theta_next; res[2] = nu_next; res[3] = dnu;
  PLANT(arg, res, iw, w, 0);
}

static void advance(void) {
  copy(qb, qb_next, 7); copy(theta, theta_next, LOOP_N); copy(nu, nu_next, 6 + LOOP_N);
}

static void commit_estimator(void) {
  casadi_real *committed = est_next;
  est_next = est_state;
  est_state = committed;
  copy(h, h_next, 10); copy(h_control, h_control_next, 10); copy(L, L_next, 3);
#if LOOP_TORQUE && LOOP_EST_SIGMA >= 0
  copy(h_sigma, est_diag + LOOP_EST_SIGMA, 10);    /* the committed estimate's */
#endif
}

static long k;     /* the next row */

/* The state before row 0: the scenario's initial state, the estimator's outputs of its initial state. */
void loop_begin(void) {
  int at;
  copy(qb, loop_qb0, 7); copy(theta, loop_theta0, LOOP_N); copy(nu, loop_nu0, 6 + LOOP_N);
  copy(est_state, loop_est_state0, LOOP_EST_STATE); copy(ctl_state, loop_ctl_state0, LOOP_CTL_STATE);
#if LOOP_NOISE
  copy(encoder, loop_encoder0, LOOP_N);
#endif
  for (at = 0; at < WIDTH; ++at)            /* no sample yet: nothing of a previous run */
    sample[at] = accepted_s[at] = est_in[at] = ctl_in[at] = 0;
  for (at = 0; at < 6 + LOOP_N; ++at) dnu[at] = est_dnu[at] = 0;
  sample_t = accepted_t = has_accepted = est_t = 0;
#if LOOP_FAULTS
  previous_t = has_previous = 0;
  for (at = 0; at < WIDTH; ++at) previous[at] = 0;
#endif
  for (at = 0; at < 3; ++at) L_next[at] = (casadi_real)NAN;   /* the derivative form has no L */
#if LOOP_TORQUE
  any_accepted = 0;
#endif
  estimator(0.0, 0.0);                     /* no sample: the outputs of the initial state */
  commit_estimator();
#if LOOP_TORQUE
  copy(h_prior, h_control, 10);            /* the prior mean, as the controller takes it */
#if LOOP_EST_SIGMA < 0
  for (at = 0; at < 10; ++at) h_sigma[at] = (casadi_real)NAN;     /* no covariance: drive_model keeps h_control */
#endif
#endif
  k = 0;
}

/* The next `count` rows of the run (fewer after its last, row LOOP_STEPS); 0, or 3 when the sensor errors ran
 * out. Rows are written through loop_output() as they are done, so a caller may run a long scenario a piece at a
 * time. */
int loop_rows(long count) {
  int at;
  for (; count > 0 && k <= LOOP_STEPS; --count, ++k) {
    casadi_real t = (casadi_real)k * loop_dt, k_real = (casadi_real)k;
    at = put(0, &k_real, 1);
    at = put(at, qb, 7); at = put(at, theta, LOOP_N); at = put(at, nu, 6 + LOOP_N);
    if (!measure(t)) return 3;
    at = put(at, sample, WIDTH);
    at = put(at, h, 10); at = put(at, L, 3); at = put(at, h_control, 10);
    if (k == LOOP_STEPS) {
      at = put_nan(at, LOOP_N + 6 + LOOP_N + LOOP_CTL_DIAG + LOOP_EST_DIAG + LOOP_N + 1 + 2 * LOOP_N * LOOP_TORQUE
                       + 3 * LOOP_CLOCKS + LOOP_USED_ROWS);
      loop_output(row, at);
      continue;
    }
    screen();
#if LOOP_CONCURRENT
    TIMED(0, controller(t, reason < 0 ? 1.0 : 0.0));
    actuate(t);
    TIMED(2, DRIVE(reason < 0 ? 1.0 : 0.0); plant());
    TIMED(1, estimator(t, reason < 0 ? 1.0 : 0.0));
#else
    TIMED(1, estimator(t, reason < 0 ? 1.0 : 0.0));
    if (est_diag[LOOP_EST_OUTLIER] > 0) reason = LOOP_REASON_OUTLIER;
    TIMED(0, controller(t, reason < 0 ? 1.0 : 0.0));
    actuate(t);
    TIMED(2, DRIVE(reason < 0 ? 1.0 : 0.0); plant());
#endif
    advance();
    commit_estimator();
    if (reason < 0) {
      copy(accepted_s, sample, WIDTH);
      accepted_t = sample_t;
      has_accepted = 1;
    }
    at = put(at, ddtheta, LOOP_N); at = put(at, dnu, 6 + LOOP_N);
    at = put(at, ctl_diag, LOOP_CTL_DIAG); at = put(at, est_diag, LOOP_EST_DIAG);
    at = put(at, applied, LOOP_N); at = put(at, &reason, 1);
#if LOOP_TORQUE
    at = put(at, tau_cmd, LOOP_N); at = put(at, tau_applied, LOOP_N);
#endif
#if LOOP_CLOCKS
    at = put(at, clocks, 3);
#endif
#if LOOP_USED_ROWS
    at = est_diag[LOOP_EST_USED] > 0 ? put(put(at, A, LOOP_USED_ROWS - LOOP_ROWS_B), b, LOOP_ROWS_B)
                                     : put_nan(at, LOOP_USED_ROWS);
#endif
    loop_output(row, at);
  }
  return 0;
}

#ifdef LOOP_LIBRARY
/* The estimate the next row starts with (h_control, then L): where a caller stops the run between two pieces. */
void loop_estimate(casadi_real *out) {
  copy(out, h_control, 10);
  copy(out + 10, L, 3);
}
#else
int main(void) {
  loop_begin();
  loop_finish(loop_rows(LOOP_STEPS + 1));
  return 0;
}
#endif
