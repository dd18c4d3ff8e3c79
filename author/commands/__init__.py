"""The subcommands of `shiftfeel`, one module each with `add_parser(subparsers, name)` and `run(args)`, listed
by name in `author/cli.py` (`COMMANDS`), the only module that imports them. A command module imports JAX only
inside `run`, so that building the parser stays fast."""
