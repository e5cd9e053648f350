/* ---- oscarm batch drivers: one compiled function evaluated over many states ----
   A template of oscarm.symbolic.codegen (its fields, upper-case names between at signs, are filled by the generator), pasted after
   CasADi's code and the emitted structure-of-arrays functions; compiled as units, it is in the emitted functions' unit and
   calls CasADi's through the declarations before them. */
#include <stdlib.h>
typedef int (*oscarm_eval_t)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*oscarm_work_t)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);
typedef void (*oscarm_soa_t)(const double* const*, double* const*);
static const oscarm_eval_t oscarm_eval_table[] = {@EVAL@};
static const oscarm_work_t oscarm_work_table[] = {@WORK@};
static const oscarm_soa_t oscarm_soa_table[] = {@SOA@};
static const int oscarm_n_in[] = {@NIN@};
static const int oscarm_n_out[] = {@NOUT@};
@SIZES@
static const int* const oscarm_in_sizes[] = {@INSZ@};
static const int* const oscarm_out_sizes[] = {@OUTSZ@};
#define OSCARM_N_BATCH ((int)(sizeof(oscarm_n_in) / sizeof(int)))
/* The most inputs or outputs oscarm_batch_fast gathers (its pointer arrays are on the stack). */
#define OSCARM_MAX_ARGS 16

/* Evaluate function `fid` for states i = 0..n-1 with CasADi's code, one state at a time.
   Input k of state i starts at in[k] + i * in_stride[k] (a stride of 0 shares one input by all
   states); output k at out[k] + i * out_stride[k]. Returns 0, or 1 + the first state whose
   evaluation failed (1 also for an unknown fid or a failed allocation). The caller checks the
   arrays' sizes and nthreads (oscarm.runtime.library); this code trusts them. */
CASADI_SYMBOL_EXPORT long long oscarm_batch(int fid, long long n, const casadi_real* const* in,
    const long long* in_stride, casadi_real* const* out, const long long* out_stride,
    int nthreads) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  long long failed = 0;
  if (fid < 0 || fid >= OSCARM_N_BATCH) return 1;
  oscarm_work_table[fid](&sz_arg, &sz_res, &sz_iw, &sz_w);
#pragma omp parallel num_threads(nthreads > 0 ? nthreads : 1) if(n > 256)
  {
    const casadi_real** arg = (const casadi_real**)calloc(sz_arg + 1, sizeof(*arg));
    casadi_real** res = (casadi_real**)calloc(sz_res + 1, sizeof(*res));
    casadi_int* iw = (casadi_int*)malloc((sz_iw + 1) * sizeof(*iw));
    casadi_real* w = (casadi_real*)malloc((sz_w + 1) * sizeof(*w));
    const int n_in = oscarm_n_in[fid], n_out = oscarm_n_out[fid];
    const int ok = arg && res && iw && w;
    long long i;
    int k;
    if (!ok) {
#pragma omp critical
      failed = 1;
    }
#pragma omp for schedule(static)
    for (i = 0; i < n; ++i) {
      if (!ok) continue;  /* every thread reaches the worksharing loop, as OpenMP requires */
      for (k = 0; k < n_in; ++k) arg[k] = in[k] + i * in_stride[k];
      for (k = 0; k < n_out; ++k) res[k] = out[k] + i * out_stride[k];
      if (oscarm_eval_table[fid](arg, res, iw, w, 0)) {
#pragma omp critical
        if (!failed || i + 1 < failed) failed = i + 1;
      }
    }
    free(arg); free(res); free(iw); free(w);
  }
  return failed;
}

/* As oscarm_batch, but states are gathered 8 at a time into structure-of-arrays buffers and
   evaluated by the emitted vector code (a short last block repeats its last state). Returns 1
   for a function without emitted code (its table entry is null; the runtime does not ask). */
CASADI_SYMBOL_EXPORT long long oscarm_batch_fast(int fid, long long n, const casadi_real* const* in,
    const long long* in_stride, casadi_real* const* out, const long long* out_stride, int nthreads) {
  const int n_in = fid >= 0 && fid < OSCARM_N_BATCH ? oscarm_n_in[fid] : 0;
  const int n_out = fid >= 0 && fid < OSCARM_N_BATCH ? oscarm_n_out[fid] : 0;
  const int* isz;
  const int* osz;
  long long n_blocks = (n + 7) / 8;
  long long failed = 0;
  int total_in = 0, total_out = 0, k;
  if (fid < 0 || fid >= OSCARM_N_BATCH || !oscarm_soa_table[fid] || n_in > OSCARM_MAX_ARGS
      || n_out > OSCARM_MAX_ARGS) return 1;
  isz = oscarm_in_sizes[fid];
  osz = oscarm_out_sizes[fid];
  for (k = 0; k < n_in; ++k) total_in += isz[k];
  for (k = 0; k < n_out; ++k) total_out += osz[k];
#pragma omp parallel num_threads(nthreads > 0 ? nthreads : 1) if(n_blocks > 32)
  {
    double* ibuf = (double*)malloc((total_in * 8 + 1) * sizeof(double));
    double* obuf = (double*)malloc((total_out * 8 + 1) * sizeof(double));
    const double* iptr[OSCARM_MAX_ARGS];
    double* optr[OSCARM_MAX_ARGS];
    const int ok = ibuf && obuf;
    long long b;
    int at = 0, kk, e, l;
    if (!ok) {
#pragma omp critical
      failed = 1;
    }
    for (kk = 0; kk < n_in; ++kk) { iptr[kk] = ibuf + at * 8; at += isz[kk]; }
    at = 0;
    for (kk = 0; kk < n_out; ++kk) { optr[kk] = obuf + at * 8; at += osz[kk]; }
#pragma omp for schedule(static)
    for (b = 0; b < n_blocks; ++b) {
      long long lanes = n - b * 8 < 8 ? n - b * 8 : 8;
      if (!ok) continue;
      for (kk = 0; kk < n_in; ++kk) {
        double* dst = (double*)iptr[kk];
        for (l = 0; l < 8; ++l) {
          const double* src = in[kk] + (b * 8 + (l < lanes ? l : lanes - 1)) * in_stride[kk];
          for (e = 0; e < isz[kk]; ++e) dst[e * 8 + l] = src[e];
        }
      }
      oscarm_soa_table[fid](iptr, optr);
      for (kk = 0; kk < n_out; ++kk)
        for (l = 0; l < lanes; ++l) {
          double* dst = out[kk] + (b * 8 + l) * out_stride[kk];
          for (e = 0; e < osz[kk]; ++e) dst[e] = optr[kk][e * 8 + l];
        }
    }
    free(ibuf); free(obuf);
  }
  return failed;
}

/* Exported for the tests, which check the inline sin and cos of vector_math.h against libm. */
CASADI_SYMBOL_EXPORT void oscarm_sincos_array(long long n, const double* x, double* s, double* c) {
  long long i;
#pragma omp simd
  for (i = 0; i < n; ++i) { s[i] = oscarm_sin(x[i]); c[i] = oscarm_cos(x[i]); }
}
