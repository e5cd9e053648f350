/* oscarm: what CasADi's code defines, for a compilation unit that does not hold that code (the
   same definitions; skipped where CasADi's code came first). A template of oscarm.symbolic.codegen. */
#include <math.h>
#include <stdlib.h>
#ifndef casadi_real
#define casadi_real double
#endif
#ifndef casadi_int
#define casadi_int long long int
#endif
#ifndef CASADI_SYMBOL_EXPORT
#define CASADI_SYMBOL_EXPORT
#endif
