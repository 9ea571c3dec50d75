"""Engineering benchmarks: what the product costs and holds (env and training speed against
their peers, streaming, several web processes, studies, clips, limits, jobs, a refactor against
its base revision, the comment themes' threshold), each written to its section of
docs/benchmarks.md (or, where docs quote it, printed)."""
