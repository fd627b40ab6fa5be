"""Speed: ``ems bench`` (:mod:`~experiments.speed.bench`, timing the fused kernel beside the C reference of
``benchmarks/c_reference``) and the ahead-of-time compile of the Numba kernels (:mod:`~experiments.speed.warmup`)."""
