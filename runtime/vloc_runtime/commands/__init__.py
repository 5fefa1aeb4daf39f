"""One module per ``vloc-runtime`` subcommand."""
