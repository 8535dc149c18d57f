"""The test suite: ``tests/helpers`` holds what several test modules share, ``conftest.py`` the
shared fixtures; test modules import from neither each other nor anything else in ``tests/``."""
