"""The play engine: people, scripted bots and trained policies play a game through one door.

- `protocol`: the wire format of `/ws/play/{game}` (docs/protocol.md is its guide for clients).
- `actors`: who decides each tick's action (`HumanActor`, `BotActor`, `PolicyActor`).
- `episode`: the records a session hands to its sink, and the session states.
- `frames`: a connection's outbox (`FrameStream`), JPEG encoding, ack-driven flow control.
- `session`: `PlaySession`, one episode ticking at the game's rate, and its clocks.
- `hub`: `PlayHub`, the live sessions of a server process, and each socket's conversation.
- `recorder`: the database sink (`Recorder`), batched writes from one thread.
- `client`: a Python client of the protocol; `commands`: `humanlike bot record`/`export demos`.
"""
