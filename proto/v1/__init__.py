"""Pomona wire contract v1: messages (``messages``), key expressions and QoS (``keys``)."""

from proto.codec import decode, encode
from proto.errors import DecodeError
from proto.v1.messages import *  # noqa: F403
from proto.v1.messages import MESSAGE_TYPES, VERSION

__all__ = ["MESSAGE_TYPES", "VERSION", "DecodeError", "decode", "encode"]
