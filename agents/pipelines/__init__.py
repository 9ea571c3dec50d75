"""The paper's pipelines as library functions: teacher → demonstrations → students → evaluation
→ the paper's table and its shape.

A package rather than two loose modules, because the pipelines share pieces that are neither
trainers nor evaluation: naming the phase of a trainer's progress, stopping between stages, the
checks of the paper's ordering with their Welch test, and the α sweep (its students, CSV and
plot), which a `sweep_alpha` job runs on its own as well as inside a reproduction.

- `agents.pipelines.common`: `PipelineStopped`, `phase_progress`, `WelchTest`, `ShapeCheck`;
- `agents.pipelines.sweep`: the α sweep of the discrete games (Fig. 4 and 6);
- `agents.pipelines.discrete`: Apple and Gopher (Tables 1-2): DQN teacher, bot demonstrations,
  distilled students over α;
- `agents.pipelines.racer`: the racer (Table 3, Fig. 8): DDPG teacher, τ_RL, GAIL and hybrid
  GAIL students;
- `agents.pipelines.data_size_curves`: Apple's students against the demo frames, per
  demonstrator style;
- `agents.pipelines.reports`: the Markdown of docs/results.md's sections, from the results.

Each pipeline is a recipe dataclass (its defaults are the bench's) and one function per stage;
every stage takes `progress` and `should_stop` and hands them to its trainer under a phase name
("teacher", "α = 0.5", "evaluation"). The results are dataclasses; `reports` writes
docs/results.md's sections from them, and the scripts under `bench/paper/` run the pipelines and
write those sections.
"""
