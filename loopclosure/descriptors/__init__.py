"""Place descriptors behind one protocol and one registry (`get_descriptor(name, **params)`)."""
from loopclosure.descriptors.base import available, get_descriptor
from loopclosure.types import Description, Descriptor

__all__ = ["Description", "Descriptor", "available", "get_descriptor"]
