"""Benchmarks and the paper's reproductions, run as `python -m bench.perf.X` and
`python -m bench.paper.X` from the project root.

- `bench.perf`: engineering benchmarks (speed, load, limits, the cost of a design), each writing
  its `## ` section of docs/benchmarks.md or printing what that page quotes.
- `bench.paper`: the paper's reproductions and the investigations docs/results.md quotes, each
  writing its section of docs/results.md or data under docs/results/.
- Here, what both share: flags derived from a dataclass (`cli`), a document's `## ` section
  (`doc_sections`), the paths they write (`paths`), the web service in a child process and
  its clients' timings (`web_server`), scratch PostgreSQL databases (`databases`).

The library never imports this package. The tests import only `bench.cli` (the flags every
script derives from its recipe); the section writers and helpers they check live in the
library (`agents.pipelines.reports`, `agents.pipelines.data_size_curves`).
"""
