/* The closed loop's output on a host: every row as raw casadi_real values on stdout, through a 1 MB buffer (the
 * default one, the file's 4 kB block, made 5,352 write calls for the 22 MB of a 200 s run; this one 21); its input:
 * the sensor errors from the file loop_errors_path (raw casadi_real values, one sample's after the other). */
#include <stdio.h>
#include <stdlib.h>

#include "loop_data.h"

void loop_output(const casadi_real *row, int count) {
  static int buffered;
  static char buffer[1 << 20];
  if (!buffered) {
    setvbuf(stdout, buffer, _IOFBF, sizeof buffer);
    buffered = 1;
  }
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
