"""Record and replay the bus in MCAP (``pomona record`` / ``pomona replay`` / ``pomona export-foxglove``).

Operator tools, not a pipeline stage: a recording holds every bus message as its raw msgpack bytes, one
MCAP channel per key, so a session can be replayed, re-processed with today's models
(``pomona up --source FILE.mcap``) or opened in Foxglove.
"""
