"""Studies over many runs: sweeps, their tables and maps. Imports run, report, analysis,
results and config."""
