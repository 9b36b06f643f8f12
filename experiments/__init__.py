"""Experiment configs (ml_collections ``get_config(arg)`` files), one folder per stage, one file per paper row."""
