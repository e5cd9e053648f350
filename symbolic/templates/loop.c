/* ---- oscarm closed-loop drivers: the loop over samples and designs, with online metrics ----
   A template of oscarm.symbolic.closed_loop (its fields, upper-case names between at signs, are filled by the generator), pasted
   after CasADi's code and the emitted structure-of-arrays start-state functions, and ahead of
   the emitted step and sub-step of each lane width.
   Per sample the drivers call the step (the sample's work and the first RK4 sub-step of dt),
   then the sub-step substeps - 1 times: the count is a run-time input, not unrolled code.
   The file compiles whole, or as OSCARM_UNITS units in parallel (-DOSCARM_UNIT=0, 1, ...:
   oscarm.runtime.build): this part is in every unit; each lane width's step and driver block in
   one of them. */
#include <math.h>
#include <stdlib.h>
#include <string.h>
/* Sizes and offsets of the state, observation and metrics vectors: oscarm.manifest's layouts,
   as the manifest records them. */
@LAYOUTS@
#define OSC_M @M@
#define OSC_NQ @NQ@
#define OSC_NB @NB@ /* base joints */
#define OSC_NIN @NIN@ /* the inputs after s and t: @INNAMES@ */
static const int osc_in_size[OSC_NIN] = {@INSIZES@};

/* Everything a driver needs, in one struct (oscarm.runtime.simulation mirrors it in ctypes and
   checks its size against oscarm_loop_args_size() when it loads the kernel).
   Input j of design d at sample k is in[j] + d * stride_design[j] + k * stride_sample[j]; the
   first OSC_NSTREAM inputs are streamed (w per sample, exc per sub-step: sub-step j_sub of the
   sample reads OSC_EXC_SUB * j_sub values further on, its stage times' excitation). */
typedef struct {
  long long n_designs;            /* designs in the batch */
  long long n_samples;            /* N: samples after t = 0 */
  double T;                       /* sampling period, s */
  long long substeps;             /* RK4 sub-steps per sample, T / dt (>= 1) */
  double dt;                      /* RK4 sub-step, s: sub-step j of sample k starts at k T + j dt */
  const double* s0;               /* initial states: design d at s0 + d * s0_stride */
  long long s0_stride;
  const double* const* in;        /* the OSC_NIN inputs */
  const long long* stride_design;
  const long long* stride_sample;
  double* obs_out;                /* NULL, or (n_designs, n_samples + 1, OSC_NOBS) observations */
  double* state_out;              /* NULL, or (n_designs, n_samples + 1, OSC_NS) states */
  double* metrics;                /* (n_designs, OSC_NMET) */
  long long window_start;         /* first sample of the steady-state window */
  long long* progress;            /* NULL, or a counter the driver adds the samples it simulated to;
                                     the caller makes it negative to stop the call early */
  int nthreads;
} oscarm_loop_args;

#if !defined(OSCARM_UNIT) || OSCARM_UNIT == 0
CASADI_SYMBOL_EXPORT long long oscarm_loop_args_size(void) { return (long long)sizeof(oscarm_loop_args); }
#endif

/* One block of the fast and scalar drivers per lane width (loop_block.c): internal to the
   library, and visible across its units when it is compiled in several. */
#ifdef OSCARM_UNIT
#define OSC_BLOCK __attribute__((visibility("hidden")))
#else
#define OSC_BLOCK static
#endif
OSC_BLOCK void osc_run_block1(const oscarm_loop_args* job, long long d0, long long lanes);
OSC_BLOCK void osc_run_block@W@(const oscarm_loop_args* job, long long d0, long long lanes);

/* The struct's fields as locals of a driver: its loops then read values no store can alias. */
#define OSC_UNPACK(job) \
  const long long n_samples = (job)->n_samples, s0_stride = (job)->s0_stride, window_start = (job)->window_start; \
  const double T = (job)->T, dt = (job)->dt; \
  const long long substeps = (job)->substeps; \
  const double* s0 = (job)->s0; \
  const double* const* in = (job)->in; \
  const long long* stride_design = (job)->stride_design; \
  const long long* stride_sample = (job)->stride_sample; \
  double* obs_out = (job)->obs_out; \
  double* state_out = (job)->state_out; \
  double* metrics = (job)->metrics; \
  long long* progress = (job)->progress

/* Samples simulated so far by this call, over all designs, into the caller's counter (NULL:
   none), which another thread may read while the call runs (a progress display). */
#define OSC_PROGRESS(count) do { if (progress) __atomic_fetch_add(progress, (long long)(count), __ATOMIC_RELAXED); } while (0)
/* Whether the caller asked the call to stop (a counter made negative: an interrupt). Read every
   1024 samples and before each block: what was computed is then discarded by the caller. */
#define OSC_STOPPED() (progress && __atomic_load_n(progress, __ATOMIC_RELAXED) < 0)

/* Online metrics of one design; obs[i * stride] is observation entry i. */
typedef struct {
  double sum_e2[OSC_M], sum_abs_tail[OSC_M], max_progress[OSC_M], sum_tau2[OSC_NQ];
  double sum_base2[OSC_NB], max_base[OSC_NB], diverged_at, reason;
  long long last_out[OSC_M], n_tail;
  int diverged;
} osc_acc;

static void osc_acc_init(osc_acc* a) {
  int i;
  memset(a, 0, sizeof(*a));
  for (i = 0; i < OSC_M; ++i) a->max_progress[i] = -INFINITY;
  a->diverged_at = NAN;
}

/* Account for sample k at time t; returns 1 if the design diverged at this sample. */
static int osc_acc_sample(osc_acc* a, const double* obs, long long stride, long long k, double t, long long window_start) {
  int i;
  for (i = 0; i < OSC_NOBS; ++i) if (!isfinite(obs[i * stride])) { a->diverged = 1; a->reason = OSC_DIVERGED_NAN; break; }
  if (!a->diverged && obs[OSC_OBS_BAD * stride] != 0) { a->diverged = 1; a->reason = obs[OSC_OBS_BAD * stride]; }
  if (a->diverged) { a->diverged_at = t; return 1; }
  if (k >= 1) {
    for (i = 0; i < OSC_M; ++i) {
      double e = obs[(OSC_OBS_E + i) * stride], progress = obs[(OSC_OBS_PROGRESS + i) * stride];
      a->sum_e2[i] += e * e;
      if (k >= window_start) a->sum_abs_tail[i] += fabs(e);
      if (progress > a->max_progress[i]) a->max_progress[i] = progress;
      if (obs[(OSC_OBS_OUTSIDE + i) * stride] != 0) a->last_out[i] = k;
    }
    if (k >= window_start) ++a->n_tail;
    for (i = 0; i < OSC_NQ; ++i) { double tau = obs[(OSC_OBS_TAU + i) * stride]; a->sum_tau2[i] += tau * tau; }
    for (i = 0; i < OSC_NB; ++i) {
      double b = obs[(OSC_OBS_BASE + i) * stride];
      a->sum_base2[i] += b * b;
      if (fabs(b) > a->max_base[i]) a->max_base[i] = fabs(b);
    }
  }
  return 0;
}

static void osc_acc_finish(const osc_acc* a, double* met, long long n_samples, double T) {
  int i;
  if (a->diverged) {
    for (i = 0; i < OSC_NMET; ++i) met[i] = NAN;
    met[OSC_MET_DIVERGED] = 1;
    met[OSC_MET_DIVERGED_AT] = a->diverged_at;
    met[OSC_MET_DIVERGED_REASON] = a->reason;
    return;
  }
  for (i = 0; i < OSC_M; ++i) {
    met[OSC_MET_RMS + i] = sqrt(a->sum_e2[i] / (double)n_samples);
    met[OSC_MET_SETTLING_TIME + i] = a->last_out[i] == n_samples ? NAN : (a->last_out[i] == 0 ? 0.0 : (double)(a->last_out[i] + 1) * T);
    met[OSC_MET_OVERSHOOT + i] = a->max_progress[i] > 1 ? a->max_progress[i] - 1 : 0.0;
    met[OSC_MET_STEADY_STATE_ERROR + i] = a->n_tail ? a->sum_abs_tail[i] / (double)a->n_tail : NAN;
  }
  for (i = 0; i < OSC_NB; ++i) {
    met[OSC_MET_BASE_RMS + i] = sqrt(a->sum_base2[i] / (double)n_samples);
    met[OSC_MET_BASE_PEAK + i] = a->max_base[i];
  }
  for (i = 0; i < OSC_NQ; ++i) met[OSC_MET_EFFORT_RMS + i] = sqrt(a->sum_tau2[i] / (double)n_samples);
  met[OSC_MET_DIVERGED] = 0;
  met[OSC_MET_DIVERGED_AT] = NAN;
  met[OSC_MET_DIVERGED_REASON] = 0;
}

static void osc_fill_nan(double* traj, long long from, long long n_samples, int width) {
  long long k;
  int i;
  if (!traj) return;
  for (k = from < 0 ? 0 : from; k <= n_samples; ++k) for (i = 0; i < width; ++i) traj[k * width + i] = NAN;
}
