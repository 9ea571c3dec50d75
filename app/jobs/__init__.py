"""Background jobs: `kinds` (what a job is, the built-in kinds), `queue` (the kinds a worker
runs, enqueueing) and `worker` (claiming and running jobs, surviving its peers' deaths)."""
