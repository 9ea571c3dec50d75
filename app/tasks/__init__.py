"""The job kinds: thin adapters from a job's parameters to one library function each, and
`KINDS`, the one list of them, handed to the worker, to `submit_job` and to the console.

Adding a kind is a module here with its `JobKind` and one line in `KINDS`. The queue engine
(`app.jobs`) sits below and imports no kind; a kind may use the engine (fan-out,
`app.jobs.children`) and the domain (`app.demos`, `app.policies`, `app.study`, `agents`).
"""

from app.jobs.kinds import NOOP, SLEEP, Registry
from app.tasks.clips import RENDER_CLIPS
from app.tasks.evaluation import EVALUATE
from app.tasks.judge import JUDGE
from app.tasks.recording import EXPORT_DEMOS, RECORD_DEMOS
from app.tasks.reproduce import REPRODUCE
from app.tasks.sweep import SWEEP_ALPHA
from app.tasks.themes import COMMENT_THEMES
from app.tasks.training import TRAIN_DDPG, TRAIN_DQN, TRAIN_GAIL, TRAIN_STUDENT

KINDS = Registry(
    (
        NOOP,
        SLEEP,
        TRAIN_DQN,
        TRAIN_DDPG,
        TRAIN_STUDENT,
        TRAIN_GAIL,
        EVALUATE,
        RECORD_DEMOS,
        EXPORT_DEMOS,
        RENDER_CLIPS,
        SWEEP_ALPHA,
        REPRODUCE,
        JUDGE,
        COMMENT_THEMES,
    )
)
