"""Command-line subcommands of the instrument library (no web layer needed)."""
