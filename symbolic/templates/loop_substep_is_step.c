/* A template of oscarm.symbolic.closed_loop, filled once per lane width W = @W@: in continuous
   mode a sub-step is the step itself (the controller runs in every RK4 stage), so the emitted
   sub-step calls the emitted step and drops its observations instead of being a second copy of
   its code. The extra input (the held efforts) is not read. */
static void oscarm_loop_substep_soa@W@_invariant(const double* const* in, double* restrict c) {
  oscarm_loop_soa@W@_invariant(in, c);
}
static void oscarm_loop_substep_soa@W@(const double* const* in, double* const* out, const double* restrict c) {
  double unused_obs[OSC_NOBS * @W@];
  double* outs[2];
  outs[0] = out[0];
  outs[1] = unused_obs;
  oscarm_loop_soa@W@(in, outs, c);
}
