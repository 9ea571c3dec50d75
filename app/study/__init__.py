"""Studies: double-blind human-or-machine judgements of clips of recorded episodes.

`app.study.clips` renders the clips (a recorded episode replayed through the game's renderer, a
seeded window of it, encoded as H.264 MP4 under an opaque random token).
"""
