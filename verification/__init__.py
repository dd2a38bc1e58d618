"""Loop verification: initial guess, ICP registration and acceptance tests."""
import logging

logging.getLogger(__name__).addHandler(logging.NullHandler())
