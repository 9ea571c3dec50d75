"""The games people play and agents learn: Apple, Gopher and Racer as Gymnasium environments.

Importing this package registers `humanlike/Apple-v0`, `humanlike/Gopher-v0` and
`humanlike/Racer-v0` with Gymnasium and fills `GAMES`, the one table the service, the recorder,
the bots and the agents read a game's facts from. The contracts a game fulfils (`GameSpec`,
`KeyMap`, `Bot`) are defined in `games.spec` and re-exported here.
"""

from games import apple, gopher, racer
from games.spec import GAMES, Bot, GameSpec, KeyMap, no_such_game, register_game, spec_for_env

__all__ = [
    "GAMES",
    "Bot",
    "GameSpec",
    "KeyMap",
    "apple",
    "gopher",
    "no_such_game",
    "racer",
    "register_game",
    "spec_for_env",
]
