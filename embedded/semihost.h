/* ARM semihosting (bkpt 0xAB), as QEMU implements it with -semihosting-config enable=on,target=native. */
#ifndef SEMIHOST_H
#define SEMIHOST_H
#include <stdint.h>

void semihost_write(const char *text);           /* SYS_WRITE0: a NUL-terminated string to stdout */
void semihost_exit(int code) __attribute__((noreturn));   /* SYS_EXIT(_EXTENDED): QEMU exits with code */
void semihost_hex(const void *data, unsigned bytes);       /* raw bits of a value as hex, integer code only */
int semihost_open(const char *path);                       /* SYS_OPEN for reading (binary): a handle or -1 */
unsigned semihost_read(int handle, void *data, unsigned bytes);   /* SYS_READ: how many bytes were NOT read */
#endif
