"""Subcommands of ``i2p-rec`` (see :mod:`i2p_rec_core.jobs.cli`)."""
