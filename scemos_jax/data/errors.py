"""The dataset error type, in a module of its own so that every data module can raise it without importing the
format module (scemos_jax/data/format.py re-exports it)."""


class DatasetError(ValueError):
    """A dataset folder that cannot be read; the message names the file and the field."""
