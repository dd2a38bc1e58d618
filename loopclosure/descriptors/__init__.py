"""Place descriptors behind one protocol and one registry.

Importing this package imports every descriptor module so each one registers its name.
"""
from loopclosure.descriptors import fast_histogram  # noqa: F401  (registers "fast-histogram")
from loopclosure.descriptors import m2dp  # noqa: F401  (registers "m2dp")
from loopclosure.descriptors import pse_match  # noqa: F401  (registers "pse-match")
from loopclosure.descriptors import scan_context  # noqa: F401  (registers "scan-context")
from loopclosure.descriptors.base import Description, Descriptor, available, get_descriptor, register

__all__ = ["Description", "Descriptor", "available", "get_descriptor", "register"]
