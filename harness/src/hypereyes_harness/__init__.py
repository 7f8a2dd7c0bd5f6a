"""The test harness: our services as real processes (`procs`), the whole stack (`stack`),
the abuse of the fairness test (`fairness`). The tests, the benchmarks (`*/bench/`) and
the load tests use it; it uses no test."""
