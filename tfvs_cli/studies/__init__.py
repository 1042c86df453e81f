"""How a study runs: run specs, the run store, executors, the runner (see
docs/architecture.md)."""
