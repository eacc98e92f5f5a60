"""One module per ``pwm`` subcommand; each defines ``register(subparsers)`` and sets ``handler(args, settings)``."""
