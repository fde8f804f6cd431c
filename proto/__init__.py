"""Pomona wire contract. Each version lives in its own module (``proto.v1``)."""
