"""Command-line subcommands that need the web layer."""
