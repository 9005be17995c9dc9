"""The errors bus/ raises on purpose, below every room: bus.model, bus.wire, bus.can and
bus.transports raise them, and import nothing else of each other's to do so."""


class BusError(Exception):
    """Base of every error this package raises on purpose."""


class ProtocolError(BusError):
    """A message that cannot be decoded (raised by the codecs: bus.wire, bus.can)."""


class ProtocolVersionError(ProtocolError):
    """A message written by another version of the protocol (raised by the codec)."""
