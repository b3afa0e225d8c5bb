"""The ``voltsense`` command line: one module per subcommand, each with ``register``."""
