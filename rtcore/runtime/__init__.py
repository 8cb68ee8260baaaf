"""The runtime: the cyclic executive, its clocks, constant-memory timing statistics and the
process's real-time set-up. Depends on nothing of rtcore but the kernel (config, records)."""
