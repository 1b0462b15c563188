"""Offline jobs: the ``i2p-rec`` command line, training, evaluation, synthetic towns, the demo.

They call the runtime (:mod:`i2p_rec_core` outside this package) and the message tools (:mod:`msg_tools`);
nothing outside this package imports it (an import-linter contract in setup.cfg, run by ``make test``).
"""
