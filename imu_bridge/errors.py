"""Exceptions of the transport layer; the node turns them into FAILURE returns."""


class TransportError(RuntimeError):
    """A device or broker could not be opened or used; the message is for a human."""
