"""slam-compare's harness: logs, simulator, runs, metrics, plots, reports and the CLI."""
