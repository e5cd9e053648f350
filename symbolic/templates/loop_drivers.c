/* ---- oscarm closed-loop drivers over the emitted step and sub-step (the fast and the scalar path) ----
   A template of oscarm.symbolic.closed_loop (its fields, upper-case names between at signs, are filled by the generator). */
CASADI_SYMBOL_EXPORT int oscarm_simulate_fast(const oscarm_loop_args* job) {
  /* Full blocks of @W@ designs run in the vector code, the n_designs % @W@ left over one at a time
     in the same step compiled for one lane: the two round identically (the emitter fuses the
     multiply-adds itself), so a design's result does not depend on the batch it is in, bit for
     bit, and no lane is wasted on a short block. */
  const long long n_designs = job->n_designs;
  const int nthreads = job->nthreads;
  long long n_full = n_designs / @W@, n_tasks = n_full + n_designs % @W@, b;
#pragma omp parallel for num_threads(nthreads > 0 ? nthreads : 1) schedule(dynamic, 1) if(n_tasks > 1)
  for (b = 0; b < n_tasks; ++b) {
    if (b < n_full)
      osc_run_block@W@(job, b * @W@, @W@);
    else
      osc_run_block1(job, n_full * @W@ + (b - n_full), 1);
  }
  return 0;
}

/* One design at a time with the scalar emitted step (no lanes to fill): the single-trajectory path. */
CASADI_SYMBOL_EXPORT int oscarm_simulate_scalar(const oscarm_loop_args* job) {
  const long long n_designs = job->n_designs;
  const int nthreads = job->nthreads;
  long long d;
#pragma omp parallel for num_threads(nthreads > 0 ? nthreads : 1) schedule(dynamic, 1) if(n_designs > 1)
  for (d = 0; d < n_designs; ++d)
    osc_run_block1(job, d, 1);
  return 0;
}
