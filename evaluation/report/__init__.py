"""The report of a run: tables, figures, replays. Imports analysis, results and config (never run)."""
