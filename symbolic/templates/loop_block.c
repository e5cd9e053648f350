/* A template of oscarm.symbolic.closed_loop, filled once per lane width W = @W@.
   One block of the fast driver: the emitted step, @W@ designs per call in structure-of-arrays
   layout, designs d0 .. d0 + lanes - 1 (a short block would repeat its last design in the
   spare lanes and discard them; oscarm_simulate_fast gives this code full blocks). The metrics
   are accumulated lane-parallel for every lane, diverged or not: a diverged design's metrics
   are discarded at the end, so no lane needs masking in the loop. */
static void osc_run_block@W@(const oscarm_loop_args* job, long long d0, long long lanes) {
  OSC_UNPACK(job);
  double s[OSC_NS * @W@], s_next[OSC_NS * @W@], obs[OSC_NOBS * @W@], tt[@W@];
  double inbuf[OSC_NIN][@MAXIN@ * @W@], invariant[@NINV@ * @W@ + 1];
  double sum_e2[OSC_M][@W@], sum_tail[OSC_M][@W@], max_progress[OSC_M][@W@], last_out[OSC_M][@W@];
  double sum_tau2[OSC_NQ][@W@], sum_base2[@W@], max_base[@W@], nonfinite[@W@], diverged_at[@W@], reason[@W@];
  const double* args[2 + OSC_NIN];
  double* outs[2];
  int done[@W@];
  long long k, n_tail = 0;
  int i, j, l, a, alive = (int)lanes;
  for (l = 0; l < @W@; ++l) {
    long long d = d0 + (l < lanes ? l : lanes - 1);
    done[l] = l >= lanes;
    diverged_at[l] = NAN;
    reason[l] = 0;
    sum_base2[l] = 0; max_base[l] = 0;
    for (a = 0; a < OSC_M; ++a) { sum_e2[a][l] = 0; sum_tail[a][l] = 0; max_progress[a][l] = -INFINITY; last_out[a][l] = 0; }
    for (i = 0; i < OSC_NQ; ++i) sum_tau2[i][l] = 0;
    for (i = 0; i < OSC_NS; ++i) s[i * @W@ + l] = s0[d * s0_stride + i];
    for (j = 0; j < OSC_NIN; ++j)
      for (i = 0; i < osc_in_size[j]; ++i) inbuf[j][i * @W@ + l] = in[j][d * stride_design[j] + i];
  }
  args[0] = s; args[1] = tt;
  for (j = 0; j < OSC_NIN; ++j) args[2 + j] = inbuf[j];
  outs[0] = s_next; outs[1] = obs;
  /* What depends on the design's gains, parameters, reference and options alone, once. */
  oscarm_loop_soa@W@_invariant(args, invariant);
  long long counted = 0;
  for (k = 0; k <= n_samples && alive > 0; ++k) {
    double t = (double)k * T;
    if ((k & 1023) == 1023) { OSC_PROGRESS(1024 * lanes); counted += 1024; }
    for (l = 0; l < @W@; ++l) tt[l] = t;
    int refresh = 0;
    for (j = 0; j < OSC_NIN; ++j)
      if (stride_sample[j] && k > 0) {
        refresh |= j > 0; /* every input but w is hoisted */
        for (l = 0; l < @W@; ++l) {
          long long d = d0 + (l < lanes ? l : lanes - 1);
          for (i = 0; i < osc_in_size[j]; ++i) inbuf[j][i * @W@ + l] = in[j][d * stride_design[j] + k * stride_sample[j] + i];
        }
      }
    if (refresh) oscarm_loop_soa@W@_invariant(args, invariant);
    oscarm_loop_soa@W@(args, outs, invariant);
    if (state_out || obs_out)
      for (l = 0; l < lanes; ++l) {
        long long d = d0 + l;
        if (done[l]) continue;
        if (state_out) for (i = 0; i < OSC_NS; ++i) state_out[(d * (n_samples + 1) + k) * OSC_NS + i] = s[i * @W@ + l];
        if (obs_out) for (i = 0; i < OSC_NOBS; ++i) obs_out[(d * (n_samples + 1) + k) * OSC_NOBS + i] = obs[i * @W@ + l];
      }
    /* x * 0 is NaN exactly when x is NaN or infinite. */
    for (l = 0; l < @W@; ++l) nonfinite[l] = obs[OSC_OBS_BAD * @W@ + l];
    for (i = 0; i < OSC_NOBS; ++i)
      for (l = 0; l < @W@; ++l) nonfinite[l] += obs[i * @W@ + l] * 0.0;
    for (l = 0; l < lanes; ++l)
      if (!done[l] && nonfinite[l] != 0) {
        /* NaN: a non-finite observation; else the step's own reason for the state being out of bounds. */
        done[l] = 1; --alive; diverged_at[l] = t; reason[l] = nonfinite[l] != nonfinite[l] ? OSC_DIVERGED_NAN : nonfinite[l];
      }
    if (k >= 1) {
      const int tail = k >= window_start;
      n_tail += tail;
      for (a = 0; a < OSC_M; ++a)
        for (l = 0; l < @W@; ++l) {
          double e = obs[(OSC_OBS_E + a) * @W@ + l], progress = obs[(OSC_OBS_PROGRESS + a) * @W@ + l];
          sum_e2[a][l] += e * e;
          sum_tail[a][l] += tail ? fabs(e) : 0.0;
          max_progress[a][l] = progress > max_progress[a][l] ? progress : max_progress[a][l];
          last_out[a][l] = obs[(OSC_OBS_OUTSIDE + a) * @W@ + l] != 0 ? (double)k : last_out[a][l];
        }
      for (i = 0; i < OSC_NQ; ++i)
        for (l = 0; l < @W@; ++l) { double tau = obs[(OSC_OBS_TAU + i) * @W@ + l]; sum_tau2[i][l] += tau * tau; }
      for (l = 0; l < @W@; ++l) {
        double b = obs[OSC_OBS_BASE * @W@ + l];
        sum_base2[l] += b * b;
        max_base[l] = fabs(b) > max_base[l] ? fabs(b) : max_base[l];
      }
    }
    if (k == n_samples) break;
    for (l = 0; l < @W@; ++l) nonfinite[l] = 0;
    for (i = 0; i < OSC_NS; ++i)
      for (l = 0; l < @W@; ++l) nonfinite[l] += s_next[i * @W@ + l] * 0.0;
    for (l = 0; l < lanes; ++l)
      if (!done[l] && nonfinite[l] != 0) { done[l] = 1; --alive; diverged_at[l] = t + T; reason[l] = OSC_DIVERGED_NAN; }
    memcpy(s, s_next, sizeof(s));
  }
  for (l = 0; l < lanes; ++l) {
    long long d = d0 + l;
    osc_acc acc;
    osc_acc_init(&acc);
    if (!isnan(diverged_at[l])) {
      long long from = (long long)llround(diverged_at[l] / T);
      acc.diverged = 1;
      acc.diverged_at = diverged_at[l];
      acc.reason = reason[l];
      osc_fill_nan(state_out ? state_out + d * (n_samples + 1) * OSC_NS : 0, from, n_samples, OSC_NS);
      osc_fill_nan(obs_out ? obs_out + d * (n_samples + 1) * OSC_NOBS : 0, from, n_samples, OSC_NOBS);
    }
    for (a = 0; a < OSC_M; ++a) {
      acc.sum_e2[a] = sum_e2[a][l]; acc.sum_abs_tail[a] = sum_tail[a][l];
      acc.max_progress[a] = max_progress[a][l]; acc.last_out[a] = (long long)last_out[a][l];
    }
    for (i = 0; i < OSC_NQ; ++i) acc.sum_tau2[i] = sum_tau2[i][l];
    acc.sum_base2 = sum_base2[l]; acc.max_base = max_base[l]; acc.n_tail = n_tail;
    osc_acc_finish(&acc, metrics + d * OSC_NMET, n_samples, T);
  }
  /* The samples not yet counted: all of them, less the multiples of 1024 counted in the loop. */
  OSC_PROGRESS(lanes * ((n_samples + 1) - counted));
}
