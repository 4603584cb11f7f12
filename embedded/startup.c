/* Bare-metal start-up for QEMU's mps2-an386 (Cortex-M4F) and mps2-an500 (Cortex-M7): vector table, a
 * reset handler that enables the FPU before any float code runs, .data/.bss set-up, semihosting output
 * and exit code, and fault handlers that report and exit instead of hanging.
 * Hand-written (not generated); used by tests/test_embedded.py and benchmarks/bench_embedded.py.
 * Newlib's crt0 is not used: it does not boot on these boards (QEMU reports "Lockup"). */
#include <stdint.h>
#include "semihost.h"

extern uint32_t __stack_top, __data_load, __data_start, __data_end, __bss_start, __bss_end;
int main(void);

#define SCB_CPACR (*(volatile uint32_t *)0xE000ED88u)

void Reset_Handler(void) {
  uint32_t *src = &__data_load, *dst = &__data_start;
  SCB_CPACR |= 0xFu << 20;                 /* CP10 and CP11: full access to the FPU */
  __asm volatile("dsb\n\tisb" ::: "memory");
  while (dst < &__data_end) *dst++ = *src++;
  for (dst = &__bss_start; dst < &__bss_end; ++dst) *dst = 0u;
  semihost_exit(main());
}

static void fault(const char *name) {
  semihost_write("FAULT ");
  semihost_write(name);
  semihost_write("\n");
  semihost_exit(3);
}

void NMI_Handler(void) { fault("NMI"); }
void HardFault_Handler(void) { fault("HardFault"); }
void MemManage_Handler(void) { fault("MemManage"); }
void BusFault_Handler(void) { fault("BusFault"); }
void UsageFault_Handler(void) { fault("UsageFault"); }
void Default_Handler(void) { fault("unexpected interrupt"); }

typedef void (*vector)(void);
__attribute__((section(".isr_vector"), used)) static const vector vectors[16] = {
  (vector)(uintptr_t)&__stack_top, Reset_Handler, NMI_Handler, HardFault_Handler, MemManage_Handler,
  BusFault_Handler, UsageFault_Handler, 0, 0, 0, 0, Default_Handler, Default_Handler, 0, Default_Handler,
  Default_Handler,
};
