/* A template of oscarm.symbolic.closed_loop, filled once per lane width W = @W@: the staged
   kernel's RK4 (Experiment.kernel = "staged"). The expanded kernel emits the whole step (a
   sample's work and an RK4 sub-step: four stages' controller and plant) as one straight-line
   program; this one emits each stage's work once (osc_stage_*: the state's derivative in
   continuous mode; the sample's controller with the plant's first stage, and the plant's
   acceleration, in sampled mode; and the observations) and calls it from the RK4 below, so its code is a quarter to an eighth of
   the expanded one's. The RK4 arithmetic is the expanded step's, operation for operation
   (h = dt / 2, stage states z = s + h k by fused multiply-adds, s + dt / 6 (k1 + 2 k2 + 2 k3 + k4)).
   A stage reads its excitation at exc's "start" slice: the middle and end stages get exc
   shifted to theirs. */
#define OSC_LANES(body) for (l = 0; l < @W@; ++l) { body; }

/* The stage times and steps of one sub-step from t: t + dt / 2, t + dt, dt / 2, dt / 6. */
static void osc_rk4_times@W@(const double* const* in, double* t_mid, double* t_end, double* h, double* h6, double* dtl) {
  const double* t = in[1];
  const double* dt = in[@IN_CFG@] + @DT@ * @W@;
  long long l;
#pragma omp simd
  OSC_LANES(h[l] = dt[l] / 2.0; h6[l] = dt[l] / 6.0; dtl[l] = dt[l]; t_mid[l] = t[l] + h[l]; t_end[l] = t[l] + dt[l])
}

#if @SAMPLED@
/* RK4 of the plant alone over dt from in[0] at in[1] with the efforts tau held: (q, v) of
   s_out (its other entries untouched). c: the acceleration's hoisted values; first: the first
   stage's acceleration if the caller has it (the step's sample computes it), else NULL. */
static void osc_rk4_held@W@(const double* const* in, const double* tau, const double* first, double* restrict s_out,
                            const double* restrict c) {
  double z[OSC_NS * @W@], k1_own[OSC_NQ * @W@], k2[OSC_NQ * @W@], k3[OSC_NQ * @W@], k4[OSC_NQ * @W@];
  double v2[OSC_NQ * @W@], v3[OSC_NQ * @W@], t_mid[@W@], t_end[@W@], h[@W@], h6[@W@], dt[@W@];
  const double* a[4 + OSC_NIN];
  double* o[1];
  const double* s = in[0];
  const double* sq = s + @Q0@ * @W@;
  const double* sv = s + @V0@ * @W@;
  double* zq = z + @Q0@ * @W@;
  double* zv = z + @V0@ * @W@;
  int i, j;
  long long l;
  osc_rk4_times@W@(in, t_mid, t_end, h, h6, dt);
  for (j = 0; j < 3 + OSC_NIN; ++j) a[j] = in[j];
  a[3 + OSC_NIN] = tau;
  memcpy(z, s, sizeof(z));
  const double* k1 = first;
  if (!k1) {
    o[0] = k1_own;
    osc_stage_accel@W@(a, o, c);
    k1 = k1_own;
  }
  for (i = 0; i < OSC_NQ; ++i) {
#pragma omp simd
    OSC_LANES(zq[i * @W@ + l] = OSCARM_FMA(h[l], sv[i * @W@ + l], sq[i * @W@ + l]);
              v2[i * @W@ + l] = zv[i * @W@ + l] = OSCARM_FMA(h[l], k1[i * @W@ + l], sv[i * @W@ + l]))
  }
  a[0] = z; a[1] = t_mid; a[@IN_EXC@] = in[@IN_EXC@] + @EXC_MIDDLE@ * @W@; o[0] = k2;
  osc_stage_accel@W@(a, o, c);
  for (i = 0; i < OSC_NQ; ++i) {
#pragma omp simd
    OSC_LANES(zq[i * @W@ + l] = OSCARM_FMA(h[l], v2[i * @W@ + l], sq[i * @W@ + l]);
              v3[i * @W@ + l] = zv[i * @W@ + l] = OSCARM_FMA(h[l], k2[i * @W@ + l], sv[i * @W@ + l]))
  }
  o[0] = k3;
  osc_stage_accel@W@(a, o, c);
  for (i = 0; i < OSC_NQ; ++i) {
#pragma omp simd
    OSC_LANES(zq[i * @W@ + l] = OSCARM_FMA(dt[l], v3[i * @W@ + l], sq[i * @W@ + l]);
              zv[i * @W@ + l] = OSCARM_FMA(dt[l], k3[i * @W@ + l], sv[i * @W@ + l]))
  }
  a[1] = t_end; a[@IN_EXC@] = in[@IN_EXC@] + @EXC_END@ * @W@; o[0] = k4;
  osc_stage_accel@W@(a, o, c);
  for (i = 0; i < OSC_NQ; ++i) {
#pragma omp simd
    OSC_LANES(const int e = i * @W@ + l;
              s_out[@Q0@ * @W@ + e] = OSCARM_FMA(h6[l], sv[e] + 2.0 * v2[e] + 2.0 * v3[e] + zv[e], sq[e]);
              s_out[@V0@ * @W@ + e] = OSCARM_FMA(h6[l], k1[e] + 2.0 * k2[e] + 2.0 * k3[e] + k4[e], sv[e]))
  }
}

/* The step: the sample's controller (efforts and the controller's next state), the
   observations, and the first sub-step of the plant under the efforts. */
static void oscarm_loop_soa@W@_invariant(const double* const* in, double* restrict c) {
  osc_stage_sample@W@_invariant(in, c);
  osc_stage_observe@W@_invariant(in, c + @C_OBSERVE@ * @W@);
  osc_stage_accel@W@_invariant(in, c + @C_ACCEL@ * @W@);
}
static void oscarm_loop_soa@W@(const double* const* in, double* const* out, const double* restrict c) {
  double tau[OSC_NQ * @W@], k1[OSC_NQ * @W@];
  const double* a[4 + OSC_NIN];
  double* o[3];
  int j;
  for (j = 0; j < 3 + OSC_NIN; ++j) a[j] = in[j];
  a[3 + OSC_NIN] = tau;
  o[0] = out[0]; o[1] = tau; o[2] = k1;
  osc_stage_sample@W@(in, o, c);
  o[0] = out[1];
  osc_stage_observe@W@(a, o, c + @C_OBSERVE@ * @W@);
  osc_rk4_held@W@(in, tau, k1, out[0], c + @C_ACCEL@ * @W@);
}

/* A further sub-step: the plant alone under the held efforts (the sub-step's last input); the
   controller's part of the state is kept. */
static void oscarm_loop_substep_soa@W@_invariant(const double* const* in, double* restrict c) {
  osc_stage_accel@W@_invariant(in, c);
}
static void oscarm_loop_substep_soa@W@(const double* const* in, double* const* out, const double* restrict c) {
  memcpy(out[0], in[0], sizeof(double) * OSC_NS * @W@);
  osc_rk4_held@W@(in, in[3 + OSC_NIN], NULL, out[0], c);
}
#else
/* The step: RK4 of the whole state, the controller in every stage, and the observations at
   the stage's start with the efforts of its first stage. */
static void oscarm_loop_soa@W@_invariant(const double* const* in, double* restrict c) {
  osc_stage_rhs@W@_invariant(in, c);
  osc_stage_observe@W@_invariant(in, c + @C_OBSERVE@ * @W@);
}
static void oscarm_loop_soa@W@(const double* const* in, double* const* out, const double* restrict c) {
  double z[OSC_NS * @W@], k1[OSC_NS * @W@], k2[OSC_NS * @W@], k3[OSC_NS * @W@], k4[OSC_NS * @W@];
  double tau[OSC_NQ * @W@], unused[OSC_NQ * @W@], t_mid[@W@], t_end[@W@], h[@W@], h6[@W@], dt[@W@];
  const double* a[4 + OSC_NIN];
  double* o[2];
  const double* s = in[0];
  double* s_next = out[0];
  int i, j;
  long long l;
  osc_rk4_times@W@(in, t_mid, t_end, h, h6, dt);
  for (j = 0; j < 3 + OSC_NIN; ++j) a[j] = in[j];
  a[3 + OSC_NIN] = tau;
  o[0] = k1; o[1] = tau;
  osc_stage_rhs@W@(a, o, c);
  o[0] = out[1];
  osc_stage_observe@W@(a, o, c + @C_OBSERVE@ * @W@);
  o[1] = unused;
  for (i = 0; i < OSC_NS; ++i) {
#pragma omp simd
    OSC_LANES(z[i * @W@ + l] = OSCARM_FMA(h[l], k1[i * @W@ + l], s[i * @W@ + l]))
  }
  a[0] = z; a[1] = t_mid; a[@IN_EXC@] = in[@IN_EXC@] + @EXC_MIDDLE@ * @W@; o[0] = k2;
  osc_stage_rhs@W@(a, o, c);
  for (i = 0; i < OSC_NS; ++i) {
#pragma omp simd
    OSC_LANES(z[i * @W@ + l] = OSCARM_FMA(h[l], k2[i * @W@ + l], s[i * @W@ + l]))
  }
  o[0] = k3;
  osc_stage_rhs@W@(a, o, c);
  for (i = 0; i < OSC_NS; ++i) {
#pragma omp simd
    OSC_LANES(z[i * @W@ + l] = OSCARM_FMA(dt[l], k3[i * @W@ + l], s[i * @W@ + l]))
  }
  a[1] = t_end; a[@IN_EXC@] = in[@IN_EXC@] + @EXC_END@ * @W@; o[0] = k4;
  osc_stage_rhs@W@(a, o, c);
  for (i = 0; i < OSC_NS; ++i) {
#pragma omp simd
    OSC_LANES(const int e = i * @W@ + l;
              s_next[e] = OSCARM_FMA(h6[l], k1[e] + 2.0 * k2[e] + 2.0 * k3[e] + k4[e], s[e]))
  }
}
#endif
#undef OSC_LANES
