"""The subcommands of the `riskmpc` CLI (evaluation/cli.py is the entry), one module each."""
