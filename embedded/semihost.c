/* Semihosting output with integer code only: printing the raw bits keeps stdio (and its double
 * helpers) out of the float image. */
#include "semihost.h"

static uint32_t call(uint32_t op, const void *arg) {
  register uint32_t r0 __asm__("r0") = op;
  register const void *r1 __asm__("r1") = arg;
  __asm volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
  return r0;
}

void semihost_write(const char *text) { (void)call(0x04u, text); }

void semihost_exit(int code) {
  static uint32_t block[2];
  block[0] = 0x20026u;                 /* ADP_Stopped_ApplicationExit */
  block[1] = (uint32_t)code;
  (void)call(0x20u, block);            /* SYS_EXIT_EXTENDED: the exit code reaches QEMU's status */
  for (;;) {}
}

void semihost_hex(const void *data, unsigned bytes) {
  static const char digits[] = "0123456789abcdef";
  const unsigned char *p = (const unsigned char *)data;
  char text[2 * 8 + 2];
  unsigned i, n = 0;
  for (i = bytes; i-- > 0;) {          /* little-endian: the most significant byte last in memory */
    text[n++] = digits[p[i] >> 4];
    text[n++] = digits[p[i] & 0xFu];
  }
  text[n++] = ' ';
  text[n] = '\0';
  semihost_write(text);
}

int semihost_open(const char *path) {
  static uint32_t block[3];
  unsigned length = 0;
  while (path[length] != '\0') ++length;
  block[0] = (uint32_t)path;
  block[1] = 1u;                       /* mode "rb" */
  block[2] = length;
  return (int)call(0x01u, block);      /* SYS_OPEN: a handle, or -1 */
}

unsigned semihost_read(int handle, void *data, unsigned bytes) {
  static uint32_t block[3];
  block[0] = (uint32_t)handle;
  block[1] = (uint32_t)data;
  block[2] = bytes;
  return call(0x06u, block);           /* SYS_READ: the bytes NOT read (0: all of them) */
}
