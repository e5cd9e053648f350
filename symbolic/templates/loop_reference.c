/* ---- oscarm closed-loop reference driver (path "reference"), built only when asked for ----
   A template of oscarm.symbolic.closed_loop, pasted after loop.c in the unit that holds CasADi's
   generated code of the step and the sub-step, which it runs one design at a time: the
   independent check of the emitted code (it roughly doubles a real arm's source). */
/* The reference driver: CasADi's generated step and sub-step, one design at a time. */
CASADI_SYMBOL_EXPORT int oscarm_simulate(const oscarm_loop_args* job) {
  OSC_UNPACK(job);
  const long long n_designs = job->n_designs;
  const int nthreads = job->nthreads;
  casadi_int sz_arg, sz_res, sz_iw, sz_w, sub_arg, sub_res, sub_iw, sub_w;
  long long d;
  oscarm_step_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  oscarm_substep_work(&sub_arg, &sub_res, &sub_iw, &sub_w);
  /* One workspace serves both functions: the larger of each size. */
  if (sub_arg > sz_arg) sz_arg = sub_arg;
  if (sub_res > sz_res) sz_res = sub_res;
  if (sub_iw > sz_iw) sz_iw = sub_iw;
  if (sub_w > sz_w) sz_w = sub_w;
  if (sz_arg < 4 + OSC_NIN) sz_arg = 4 + OSC_NIN;
#pragma omp parallel num_threads(nthreads > 0 ? nthreads : 1) if(n_designs > 1)
  {
    const casadi_real** arg = (const casadi_real**)calloc(sz_arg + 1, sizeof(*arg));
    casadi_real** res = (casadi_real**)calloc(sz_res + 1, sizeof(*res));
    casadi_int* iw = (casadi_int*)malloc((sz_iw + 1) * sizeof(*iw));
    casadi_real* w = (casadi_real*)malloc((sz_w + 1) * sizeof(*w));
#pragma omp for schedule(dynamic, 1)
    for (d = 0; d < n_designs; ++d) {
      casadi_real s[OSC_NS], s_next[OSC_NS], s_sub[OSC_NS], obs[OSC_NOBS], t, t_sub;
      double* obs_d = obs_out ? obs_out + d * (n_samples + 1) * OSC_NOBS : 0;
      double* state_d = state_out ? state_out + d * (n_samples + 1) * OSC_NS : 0;
      osc_acc acc;
      long long k, j_sub;
      int i, j;
      if (OSC_STOPPED()) continue; /* the batch was interrupted: its results are discarded */
      osc_acc_init(&acc);
      for (i = 0; i < OSC_NS; ++i) s[i] = s0[d * s0_stride + i];
      long long counted = 0, stopped_at = -1;
      for (k = 0; k <= n_samples; ++k) {
        if ((k & 1023) == 1023) {
          OSC_PROGRESS(1024);
          counted += 1024;
          if (OSC_STOPPED()) { stopped_at = k; break; }
        }
        t = (double)k * T;
        /* The arguments of both functions: s, t, the loop inputs, T and (the sub-step's) the
           efforts held since the sample, the step's obs entries. Set anew every sample, since
           the sub-steps point the state and time elsewhere. */
        arg[0] = s; arg[1] = &t; res[0] = s_next; res[1] = obs;
        for (j = 0; j < OSC_NIN; ++j) arg[2 + j] = in[j] + d * stride_design[j] + k * stride_sample[j];
        arg[2 + OSC_NIN] = &T;
        arg[3 + OSC_NIN] = obs + OSC_OBS_TAU;
        if (oscarm_step(arg, res, iw, w, 0)) { acc.diverged = 1; acc.diverged_at = t; acc.reason = OSC_DIVERGED_NAN; break; }
        if (state_d) memcpy(state_d + k * OSC_NS, s, sizeof(s));
        if (obs_d) memcpy(obs_d + k * OSC_NOBS, obs, sizeof(obs));
        if (osc_acc_sample(&acc, obs, 1, k, t, window_start)) break;
        if (k == n_samples) break;
        /* The sample's further sub-steps, from s_next into s_sub (CasADi's code may not write
           over an input it reads), then back. */
        arg[0] = s_next; arg[1] = &t_sub; res[0] = s_sub;
        for (j_sub = 1; j_sub < substeps; ++j_sub) {
          t_sub = t + (double)j_sub * dt;
          /* The streamed excitation at this sub-step's stage times: OSC_EXC_SUB further on. */
          arg[2 + OSC_IN_EXC] = in[OSC_IN_EXC] + d * stride_design[OSC_IN_EXC] + k * stride_sample[OSC_IN_EXC]
                                + j_sub * OSC_EXC_SUB;
          if (oscarm_substep(arg, res, iw, w, 0)) { acc.diverged = 1; acc.diverged_at = t + T; acc.reason = OSC_DIVERGED_NAN; break; }
          memcpy(s_next, s_sub, sizeof(s_next));
        }
        if (acc.diverged) break;
        for (i = 0; i < OSC_NS; ++i)
          if (!isfinite(s_next[i])) { acc.diverged = 1; acc.diverged_at = t + T; acc.reason = OSC_DIVERGED_NAN; break; }
        if (acc.diverged) break;
        memcpy(s, s_next, sizeof(s));
      }
      if (acc.diverged) {
        long long from = (long long)llround(acc.diverged_at / T);
        osc_fill_nan(state_d, from, n_samples, OSC_NS);
        osc_fill_nan(obs_d, from, n_samples, OSC_NOBS);
      }
      osc_acc_finish(&acc, metrics + d * OSC_NMET, n_samples, T);
      /* The samples not yet counted: the rest of the design's, or, stopped, those it ran. */
      OSC_PROGRESS((stopped_at >= 0 ? stopped_at : n_samples + 1) - counted);
    }
    free(arg); free(res); free(iw); free(w);
  }
  return 0;
}
