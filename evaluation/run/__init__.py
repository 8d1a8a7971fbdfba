"""Running episodes: the one episode loop, one (agent, episode) task, the backends and their
worker processes, the warm-up, time limits, interrupts, progress and logs, the runner.
Imports analysis, results and config."""
