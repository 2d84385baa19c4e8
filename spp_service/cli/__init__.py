"""The ``spp`` command line: one module per subcommand group."""
