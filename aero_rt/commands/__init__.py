"""One module per ``aero-rt`` subcommand (see :mod:`aero_rt.cli`)."""
