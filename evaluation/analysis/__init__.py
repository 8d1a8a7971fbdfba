"""What the results mean: per-episode metrics, summaries, the statistics and the paper's
claims. Imports results and config."""
