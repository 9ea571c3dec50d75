"""The paper's reproductions (the discrete games' tables, the racer's, the orderings over seeds,
the data-size curves, the students in time) and the investigations docs/results.md quotes (the
Gopher teachers, BC's gap on Gopher, Gopher's students from more demo frames): each writes its
section of docs/results.md or its data under docs/results/, or prints what that page quotes."""
