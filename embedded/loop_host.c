/* The closed loop's output on a host: every row as raw casadi_real values on stdout. */
#include <stdio.h>
#include <stdlib.h>

#include "loop_data.h"

void loop_output(const casadi_real *row, int count) {
  fwrite(row, sizeof(casadi_real), (size_t)count, stdout);
}

void loop_finish(int status) {
  fflush(stdout);
  exit(status);
}
