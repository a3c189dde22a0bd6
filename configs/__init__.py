"""Experiment presets; each module defines `get_config() -> ExperimentConfig`."""
