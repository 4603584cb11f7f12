/* Portable sine and cosine (inserted by codegen/c_patches.py into the double variant, from codegen/portable_trig.c):
 * the same bits on every IEEE-754 double target compiled with -ffp-contract=off (glibc on the host, newlib on the
 * Cortex-M7, ...), so that a double build reproduces the host's numbers exactly. Argument reduction by x - k pi/2 in three parts
 * (exact products for |k| < 2^20), then the minimax kernels of FreeBSD's msun (k_sin.c, k_cos.c); at most 1 ulp
 * from the true value for |x| <= 1e6 rad; beyond that, libm's sin and cos. spacecl_sincos gives both of an angle with
 * one reduction and the same bits as spacecl_sin and spacecl_cos (codegen/c_patches.py calls it where the generated C
 * takes the sine and the cosine of one variable, and drops the functions it does not call).
 * The kernels' coefficients: Copyright (C) 1993 by Sun Microsystems, Inc. All rights reserved. Developed at
 * SunPro, a Sun Microsystems, Inc. business. Permission to use, copy, modify, and distribute this software is
 * freely granted, provided that this notice is preserved. */
static double spacecl_kernel_sin(double x, double y) {
  const double S1 = -1.66666666666666324348e-01, S2 = 8.33333333332248946124e-03,
               S3 = -1.98412698298579493134e-04, S4 = 2.75573137070700676789e-06,
               S5 = -2.50507602534068634195e-08, S6 = 1.58969099521155010221e-10;
  double z = x * x, w = z * z, v = z * x;
  double r = S2 + z * (S3 + z * S4) + z * w * (S5 + z * S6);
  return x - ((z * (0.5 * y - v * r) - y) - v * S1);
}
static double spacecl_kernel_cos(double x, double y) {
  const double C1 = 4.16666666666666019037e-02, C2 = -1.38888888888741095749e-03,
               C3 = 2.48015872894767294178e-05, C4 = -2.75573143513906633035e-07,
               C5 = 2.08757232129817482790e-09, C6 = -1.13596475577881948265e-11;
  double z = x * x, w = z * z;
  double r = z * (C1 + z * (C2 + z * C3)) + w * w * (C4 + z * (C5 + z * C6));
  double hz = 0.5 * z;
  w = 1.0 - hz;
  return w + (((1.0 - w) - hz) + (z * r - x * y));
}
/* x = k pi/2 + (*hi + *lo), |*hi + *lo| <= pi/4 (nearly); returns k mod 4 */
static int spacecl_reduce(double x, double* hi, double* lo) {
  const double invpio2 = 6.36619772367581382433e-01, pio2_1 = 1.57079632673412561417e+00,
               pio2_2 = 6.07710050630396597660e-11, pio2_2t = 2.02226624879595063154e-21;
  double k = floor(x * invpio2 + 0.5);
  double r = x - k * pio2_1, w = k * pio2_2, t = r;
  r = t - w;
  w = k * pio2_2t - ((t - r) - w);
  *hi = r - w;
  *lo = (r - *hi) - w;
  return (int)(k - 4.0 * floor(0.25 * k));
}
static double spacecl_sin(double x) {
  double hi, lo;
  if (!(fabs(x) <= 1e6)) return sin(x);
  switch (spacecl_reduce(x, &hi, &lo)) {
    case 0: return spacecl_kernel_sin(hi, lo);
    case 1: return spacecl_kernel_cos(hi, lo);
    case 2: return -spacecl_kernel_sin(hi, lo);
    default: return -spacecl_kernel_cos(hi, lo);
  }
}
static double spacecl_cos(double x) {
  double hi, lo;
  if (!(fabs(x) <= 1e6)) return cos(x);
  switch (spacecl_reduce(x, &hi, &lo)) {
    case 0: return spacecl_kernel_cos(hi, lo);
    case 1: return -spacecl_kernel_sin(hi, lo);
    case 2: return -spacecl_kernel_cos(hi, lo);
    default: return spacecl_kernel_sin(hi, lo);
  }
}
static void spacecl_sincos(double x, double* s, double* c) {
  double hi, lo, ks, kc;
  int quadrant;
  if (!(fabs(x) <= 1e6)) {
    *s = sin(x);
    *c = cos(x);
    return;
  }
  quadrant = spacecl_reduce(x, &hi, &lo);
  ks = spacecl_kernel_sin(hi, lo);
  kc = spacecl_kernel_cos(hi, lo);
  switch (quadrant) {
    case 0: *s = ks; *c = kc; break;
    case 1: *s = kc; *c = -ks; break;
    case 2: *s = -ks; *c = -kc; break;
    default: *s = -kc; *c = ks; break;
  }
}
