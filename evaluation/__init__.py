"""The shared evaluation harness: episodes, metrics, backends, results, report, CLI."""
