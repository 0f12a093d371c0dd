"""One module per ``kinemesh`` subcommand; each exposes ``register(subparsers)``."""
