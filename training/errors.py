"""The one error family of training."""


class TrainingError(Exception):
    """Shards, a model folder or an input cannot be trained on or predicted with."""
