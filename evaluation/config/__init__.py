"""What a run is: presets (TOML), --set overrides, the agents a preset selects and how they
are built, the seeds, bounded input text. Imports nothing else of riskmpc.evaluation."""
