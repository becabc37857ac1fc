"""One module per CLI subcommand; each exposes `run(args) -> int` (exit code)."""
