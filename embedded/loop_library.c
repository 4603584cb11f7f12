/* The closed loop as a library of the host's Python runtime: the default engine runs embedded/loop.c in its own
 * process this way when the C loop covers the scenario (runtime/engine.py `simulate_in_process`, runtime/loop_library.py). Built with
 * LOOP_LIBRARY (no main) against a loop_data.h whose data are variables that Python sets before loop_begin(), and
 * with LOOP_CLOCKS (each step's parts timed by loop_clock()); rows go into the caller's buffer, the sensor errors
 * come from the caller's buffer. The loop's state is static:
 * one run at a time per loaded library (the caller holds a lock). */
#define _POSIX_C_SOURCE 199309L   /* clock_gettime */
#include <time.h>

#include "loop_data.h"

void loop_begin(void);
int loop_rows(long count);

double loop_clock(void) {
  struct timespec now;
  clock_gettime(CLOCK_MONOTONIC, &now);
  return (double)now.tv_sec + 1e-9 * (double)now.tv_nsec;
}

static casadi_real *rows_out;
static long rows_written;
static const casadi_real *errors_in;
static long errors_left;

void loop_output(const casadi_real *row, int count) {
  int i;
  for (i = 0; i < count; ++i) rows_out[i] = row[i];
  rows_out += count;
  ++rows_written;
}

int loop_input(casadi_real *values, int count) {
  int i;
  if (errors_left < count) return 0;
  for (i = 0; i < count; ++i) values[i] = errors_in[i];
  errors_in += count;
  errors_left -= count;
  return count;
}

/* The run's next `count` rows into `out` (room for count * LOOP_ROW values), the sensors reading their errors
 * from `errors` (`n_errors` values: LOOP_SENSOR_ERRORS a sample; none without noise): the number of rows written,
 * or -3 when the errors ran out. */
long spacecl_loop_rows(long count, casadi_real *out, const casadi_real *errors, long n_errors) {
  int status;
  rows_out = out;
  rows_written = 0;
  errors_in = errors;
  errors_left = n_errors;
  status = loop_rows(count);
  return status != 0 ? -(long)status : rows_written;
}
