"""The trainer: takes finished episodes from supervisors, runs PPO, checkpoints, and publishes
new versions of the agentic policy (docs/training.md)."""
