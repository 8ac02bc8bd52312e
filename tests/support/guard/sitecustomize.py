"""Installs the test suite's CAN interface guard in every Python process the tests start
(``tests/conftest.py`` puts this folder on ``PYTHONPATH``)."""

import interface_guard

interface_guard.install()
