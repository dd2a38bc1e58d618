"""Loop-closure candidates: semantics, descriptors and the descriptor index."""
import logging

logging.getLogger(__name__).addHandler(logging.NullHandler())
