/* oscarm: the math of the emitted (structure-of-arrays) code. A template of
   oscarm.symbolic.codegen, pasted into every generated oscarm_model.c after CasADi's code, and
   again at the start of each further compilation unit of a closed-loop kernel (the guard keeps
   one copy when the file is compiled whole). */
#ifndef OSCARM_VECTOR_MATH_H
#define OSCARM_VECTOR_MATH_H
/* From here on the compiler fuses no multiply-add by itself (CasADi's code above keeps the
   command line's contraction): the emitter writes each fused multiply-add explicitly
   (OSCARM_FMA), so the scalar and the vector code of one step round identically and a design's
   result is the same bit for bit whichever path runs it. */
#ifdef __clang__
#pragma STDC FP_CONTRACT OFF
#else
#pragma GCC optimize ("fp-contract=off")
#endif
#ifdef __FMA__
#define OSCARM_FMA(a, b, c) fma(a, b, c)
#else
#define OSCARM_FMA(a, b, c) ((a) * (b) + (c))
#endif
/* With libmvec (OSCARM_HAVE_LIBMVEC, set by the build when -lmvec links) GCC calls its vector
   variants from simd loops; without it these are the plain libm functions. */
#ifdef OSCARM_HAVE_LIBMVEC
#define OSCARM_VECTOR_MATH __attribute__((simd("notinbranch"), const, nothrow))
#else
#define OSCARM_VECTOR_MATH __attribute__((const, nothrow))
#endif
extern double oscarm_vexp(double) __asm__("exp") OSCARM_VECTOR_MATH;
extern double oscarm_vlog(double) __asm__("log") OSCARM_VECTOR_MATH;
extern double oscarm_vpow(double, double) __asm__("pow") OSCARM_VECTOR_MATH;
/* Always inlined: a call left in a lane loop (GCC's inliner gives up on a step with many
   sines) stops the loop from vectorising. */
#define OSCARM_INLINE static inline __attribute__((always_inline))
/* Round to nearest (ties to even) for |a| < 2^51 by adding and subtracting 1.5 * 2^52. */
OSCARM_INLINE double oscarm_rint51(double a) { return (a + 6755399441055744.0) - 6755399441055744.0; }
OSCARM_INLINE double oscarm_round_nearest(double a) {
  double ax = fabs(a), r = (ax + 4503599627370496.0) - 4503599627370496.0;
  return copysign(ax < 4503599627370496.0 ? r : ax, a);
}
OSCARM_INLINE double oscarm_floor(double a) { double r = oscarm_round_nearest(a); return r - (double)(r > a); }
OSCARM_INLINE double oscarm_ceil(double a) { double r = oscarm_round_nearest(a); return r + (double)(r < a); }
/* sin and cos of one angle, inline and branch-free so that a lane loop stays vectorised and
   keeps its registers (a call into the math library spills every live vector register).
   x = n pi/2 + r with |r| <= pi/4: n rounded from x 2/pi, r by Cody-Waite reduction with pi/2
   in two parts (fused multiply-adds make each product exact, so r is accurate to ~1e-16 for
   |x| < 2^50); sin r and cos r by their Taylor series to r^17 and r^16 (truncation < 1e-18 at
   pi/4, coefficients 1/k! rounded to double); the quadrant n mod 4 picks and signs them.
   Absolute error <= 1 ulp of 1 against libm (tests/test_soa.py); NaN and +-inf give NaN.
   Valid for |x| <= 2^50 (about 1e15 rad; without fused multiply-adds the error grows as
   |x| 1e-16 beyond 3e6): a simulation whose angles go further has diverged long before, and its
   bound checks flag it. A NaN guard here cost 9 % of the scalar step (it broke if-conversion).
   Both functions evaluate the same expressions, so GCC computes them once for sin and cos of
   one x. */
OSCARM_INLINE double oscarm_sincos_pick(double x, int want_cos) {
  const double n = oscarm_rint51(x * 0.6366197723675814);
#ifdef __FMA__
  /* The third part of pi/2 (-1.5e-33) would change r by < 2e-18 for |n| < 2^50: left out. */
  const double r = fma(-n, 6.123233995736766e-17, fma(-n, 1.5707963267948966, x));
#else
  /* Without fused multiply-adds: pi/2 in 32-bit parts, so that n * part is exact for
     |n| < 2^21 (|x| < 3e6). */
  double r = x - n * 1.5707963267341256;
  r = r - n * 6.077100506303966e-11;
  r = r - n * 2.0222662487959506e-21;
#endif
  /* Estrin's scheme: the polynomials in z in three levels of fused multiply-adds instead of
     eight in a chain (the single-trajectory step is latency-bound). */
  const double z = r * r, z2 = z * z, z4 = z2 * z2;
  const double ps = OSCARM_FMA(OSCARM_FMA(OSCARM_FMA(2.8114572543455206e-15, z, -7.647163731819816e-13), z2,
                                          OSCARM_FMA(1.6059043836821613e-10, z, -2.505210838544172e-08)), z4,
                               OSCARM_FMA(OSCARM_FMA(2.7557319223985893e-06, z, -0.0001984126984126984), z2,
                                          OSCARM_FMA(0.008333333333333333, z, -0.16666666666666666)));
  const double pc = OSCARM_FMA(OSCARM_FMA(4.779477332387385e-14, z2, OSCARM_FMA(-1.1470745597729725e-11, z, 2.08767569878681e-09)), z4,
                               OSCARM_FMA(OSCARM_FMA(-2.755731922398589e-07, z, 2.48015873015873e-05), z2,
                                          OSCARM_FMA(-0.001388888888888889, z, 0.041666666666666664)));
  const double sin_r = OSCARM_FMA(r * z, ps, r), cos_r = OSCARM_FMA(z2, pc, OSCARM_FMA(-0.5, z, 1.0));
  const double quadrant = n - 4.0 * oscarm_rint51(0.25 * n); /* n mod 4, as -2 .. 2 */
  const double aq = fabs(quadrant);
  const int odd = aq == 1.0;
  if (want_cos) {
    const double v = odd ? sin_r : cos_r;
    return (aq == 2.0) | (quadrant == 1.0) ? -v : v;
  }
  const double v = odd ? cos_r : sin_r;
  return (aq == 2.0) | (quadrant == -1.0) ? -v : v;
}
OSCARM_INLINE double oscarm_sin(double x) { return oscarm_sincos_pick(x, 0); }
OSCARM_INLINE double oscarm_cos(double x) { return oscarm_sincos_pick(x, 1); }
#endif /* OSCARM_VECTOR_MATH_H */
