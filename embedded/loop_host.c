/* The closed loop's output on a host: every row as raw casadi_real values on stdout; its input: the sensor errors
 * from the file loop_errors_path (raw casadi_real values, one sample's after the other). */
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

int loop_input(casadi_real *values, int count) {
  static FILE *file;
  if (file == NULL) file = fopen(loop_errors_path, "rb");
  return file == NULL ? 0 : (int)fread(values, sizeof(casadi_real), (size_t)count, file);
}
