"""What a run leaves: the results folder (store, records, trajectories and their files,
provenance, the folder's kind). Imports config only."""
