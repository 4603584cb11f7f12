/* The closed loop's output on a board: every row as the hex bits of its values, one row a line, by
 * semihosting; END, then the exit code to QEMU. */
#include "loop_data.h"
#include "semihost.h"

void loop_output(const casadi_real *row, int count) {
  int i;
  for (i = 0; i < count; ++i) semihost_hex(&row[i], sizeof(casadi_real));
  semihost_write("\n");
}

void loop_finish(int status) {
  semihost_write("END\n");
  semihost_exit(status);
}
