"""Running on a cluster: Ray Jobs of acot commands (jobs) and the shared-storage check of a run (storage)."""
