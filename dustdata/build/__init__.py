"""The build: per-recording pipeline tasks, executors, progress; single-recording ingest."""
