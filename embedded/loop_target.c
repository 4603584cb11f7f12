/* The closed loop's output on a board: every row as the hex bits of its values, one row a line, by
 * semihosting; from the second row on, a line "ticks <hex>": timer 0's ticks (counter.h) from the end of the
 * previous row's output to the start of this one, one loop step under QEMU's -icount (the last row's: only its
 * bookkeeping, and the next sample's errors read from the host); END, then the exit code to QEMU. Its input: the
 * sensor errors from the host file loop_errors_path, by semihosting. */
#include "counter.h"
#include "loop_data.h"
#include "semihost.h"

void loop_output(const casadi_real *row, int count) {
  static int started;
  uint32_t ticks = counter_ticks();
  int i;
  for (i = 0; i < count; ++i) semihost_hex(&row[i], sizeof(casadi_real));
  semihost_write("\n");
  if (started) {
    semihost_write("ticks ");
    semihost_hex(&ticks, sizeof ticks);
    semihost_write("\n");
  }
  started = 1;
  counter_start();
}

void loop_finish(int status) {
  semihost_write("END\n");
  semihost_exit(status);
}

int loop_input(casadi_real *values, int count) {
  static int handle = -1;
  unsigned bytes = (unsigned)count * sizeof(casadi_real);
  if (handle < 0) handle = semihost_open(loop_errors_path);
  return handle < 0 ? 0 : (int)((bytes - semihost_read(handle, values, bytes)) / sizeof(casadi_real));
}
