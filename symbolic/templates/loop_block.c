/* A template of oscarm.symbolic.closed_loop, filled once per lane width W = @W@.
   One block of the fast driver: the emitted step and sub-step, @W@ designs per call in
   structure-of-arrays layout, designs d0 .. d0 + lanes - 1 (a short block would repeat its last design in the
   spare lanes and discard them; oscarm_simulate_fast gives this code full blocks). The metrics
   are accumulated lane-parallel for every lane, diverged or not: a diverged design's metrics
   are discarded at the end, so no lane needs masking in the loop. */
OSC_BLOCK void osc_run_block@W@(const oscarm_loop_args* job, long long d0, long long lanes) {
  OSC_UNPACK(job);
  if (OSC_STOPPED()) return; /* the batch was interrupted: its results are discarded */
  double s[OSC_NS * @W@], s_next[OSC_NS * @W@], s_sub[OSC_NS * @W@], obs[OSC_NOBS * @W@], tt[@W@], t_sub[@W@], TT[@W@];
  double inbuf[OSC_NIN][@MAXIN@ * @W@], invariant[@NINV@ * @W@ + 1], sub_invariant[@NINVSUB@ * @W@ + 1];
  double sum_e2[OSC_M][@W@], sum_tail[OSC_M][@W@], max_progress[OSC_M][@W@], last_out[OSC_M][@W@];
  double sum_tau2[OSC_NQ][@W@], sum_base2[OSC_NB][@W@], max_base[OSC_NB][@W@], nonfinite[@W@], diverged_at[@W@], reason[@W@];
  /* The step's arguments (s, t, the loop inputs, T) and the sub-step's (the same, from s_next
     at t_sub, and the efforts held since the sample: the tau block of the step's obs). */
  const double* args[3 + OSC_NIN];
  const double* sub_args[4 + OSC_NIN];
  double* outs[2];
  double* sub_outs[1];
  int done[@W@];
  long long k, n_tail = 0;
  int i, j, l, a, alive = (int)lanes;
  for (l = 0; l < @W@; ++l) {
    long long d = d0 + (l < lanes ? l : lanes - 1);
    done[l] = l >= lanes;
    TT[l] = T;
    diverged_at[l] = NAN;
    reason[l] = 0;
    for (i = 0; i < OSC_NB; ++i) { sum_base2[i][l] = 0; max_base[i][l] = 0; }
    for (a = 0; a < OSC_M; ++a) { sum_e2[a][l] = 0; sum_tail[a][l] = 0; max_progress[a][l] = -INFINITY; last_out[a][l] = 0; }
    for (i = 0; i < OSC_NQ; ++i) sum_tau2[i][l] = 0;
    for (i = 0; i < OSC_NS; ++i) s[i * @W@ + l] = s0[d * s0_stride + i];
    for (j = 0; j < OSC_NIN; ++j)
      for (i = 0; i < osc_in_size[j]; ++i) inbuf[j][i * @W@ + l] = in[j][d * stride_design[j] + i];
  }
  args[0] = s; args[1] = tt;
  for (j = 0; j < OSC_NIN; ++j) args[2 + j] = inbuf[j];
  args[2 + OSC_NIN] = TT;
  outs[0] = s_next; outs[1] = obs;
  sub_args[0] = s_next; sub_args[1] = t_sub;
  for (j = 0; j < OSC_NIN; ++j) sub_args[2 + j] = inbuf[j];
  sub_args[2 + OSC_NIN] = TT;
  sub_args[3 + OSC_NIN] = obs + OSC_OBS_TAU * @W@;
  sub_outs[0] = s_sub;
  /* What depends on the design's gains, parameters, reference and options alone, once (the
     sub-step's only when it runs: with dt = T it never does). */
  oscarm_loop_soa@W@_invariant(args, invariant);
  if (substeps > 1) oscarm_loop_substep_soa@W@_invariant(sub_args, sub_invariant);
  long long counted = 0, stopped_at = -1;
  for (k = 0; k <= n_samples && alive > 0; ++k) {
    double t = (double)k * T;
    if ((k & 1023) == 1023) {
      OSC_PROGRESS(1024 * lanes);
      counted += 1024;
      if (OSC_STOPPED()) { stopped_at = k; break; }
    }
    for (l = 0; l < @W@; ++l) tt[l] = t;
    int refresh = 0;
    for (j = 0; j < OSC_NIN; ++j)
      if (stride_sample[j] && k > 0) {
        refresh |= j >= OSC_NSTREAM; /* every input but the streamed w and exc is hoisted */
        for (l = 0; l < @W@; ++l) {
          long long d = d0 + (l < lanes ? l : lanes - 1);
          for (i = 0; i < osc_in_size[j]; ++i) inbuf[j][i * @W@ + l] = in[j][d * stride_design[j] + k * stride_sample[j] + i];
        }
      }
    if (refresh) {
      oscarm_loop_soa@W@_invariant(args, invariant);
      if (substeps > 1) oscarm_loop_substep_soa@W@_invariant(sub_args, sub_invariant);
    }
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
      for (i = 0; i < OSC_NB; ++i)
        for (l = 0; l < @W@; ++l) {
          double b = obs[(OSC_OBS_BASE + i) * @W@ + l];
          sum_base2[i][l] += b * b;
          max_base[i][l] = fabs(b) > max_base[i][l] ? fabs(b) : max_base[i][l];
        }
    }
    if (k == n_samples) break;
    /* The sample's further sub-steps, from s_next into s_sub (the emitted code's restrict
       pointers may not alias), then back. The state is checked once, after the last of them,
       as when they were unrolled into the step (a NaN carries through RK4's sums). */
    for (long long j_sub = 1; j_sub < substeps; ++j_sub) {
      for (l = 0; l < @W@; ++l) t_sub[l] = t + (double)j_sub * dt;
      if (OSC_EXC_SUB && stride_sample[OSC_IN_EXC]) /* the excitation at this sub-step's stage times */
        for (l = 0; l < @W@; ++l) {
          long long d = d0 + (l < lanes ? l : lanes - 1);
          for (i = 0; i < osc_in_size[OSC_IN_EXC]; ++i)
            inbuf[OSC_IN_EXC][i * @W@ + l] = in[OSC_IN_EXC][d * stride_design[OSC_IN_EXC] + k * stride_sample[OSC_IN_EXC]
                                                            + j_sub * OSC_EXC_SUB + i];
        }
      oscarm_loop_substep_soa@W@(sub_args, sub_outs, sub_invariant);
      memcpy(s_next, s_sub, sizeof(s_next));
    }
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
    for (i = 0; i < OSC_NB; ++i) { acc.sum_base2[i] = sum_base2[i][l]; acc.max_base[i] = max_base[i][l]; }
    acc.n_tail = n_tail;
    osc_acc_finish(&acc, metrics + d * OSC_NMET, n_samples, T);
  }
  /* The samples not yet counted: all of them (or, stopped, those that ran), less the multiples of
     1024 counted in the loop. */
  OSC_PROGRESS(lanes * ((stopped_at >= 0 ? stopped_at : n_samples + 1) - counted));
}
