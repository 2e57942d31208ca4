"""The harness's benchmarks and fault bench (what prints figures; not used by the service)."""
