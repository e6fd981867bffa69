"""LDM core: everything that computes — specs, storage, environments API, AutoRL, data, model, training, evaluation."""

__version__ = "0.1.0"
