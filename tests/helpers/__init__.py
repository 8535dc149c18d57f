"""What several test modules share (imported as ``tests.helpers.<module>``); no test module
imports another. Kept free of imports here: spawn workers and ``python -m inmp.train``
subprocesses import single helper modules (``fake_episodes``, ``fault_inject``)."""
