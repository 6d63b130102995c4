"""The one contract between processes: messages, Zenoh keys, msgpack codec and validation.

Pure data and codec: nothing here imports zenoh. See docs/interfaces.md.
"""

from interfaces.codec import DecodeError, FieldError, FieldSpec, Message, decode_as, encode
from interfaces.keys import TOPICS, Topic, decode, message_type, topic_for
from interfaces.messages import MESSAGES

__all__ = [
    "MESSAGES",
    "TOPICS",
    "DecodeError",
    "FieldError",
    "FieldSpec",
    "Message",
    "Topic",
    "decode",
    "decode_as",
    "encode",
    "message_type",
    "topic_for",
]
