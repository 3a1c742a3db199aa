"""The build: per-recording pipeline tasks, executors, progress; single-recording ingest."""

#: Where a build keeps its per-recording state (here, not in :mod:`dustdata.build.state`, so that
#: the command can tell a first build before it imports the build's modules).
STATE_DIR = ".state"
