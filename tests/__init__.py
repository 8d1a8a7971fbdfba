"""The test suite, a package: its helpers import as ``from .helpers import ...`` (pytest's
``--import-mode=importlib`` imports every test module as ``tests.<name>``), with no edit of
``sys.path``. The test agents (``test_harness_agents.py``, ``hostile_agents.py``) stay
plain modules: the runs under test load them by ``module:Class`` from ``PYTHONPATH``."""
