"""Shared by both stages: formats, datasets, geometry, label splits, the shard format, synthetic data.

Nothing in here knows about training; `stylegen` and `trainer` import `common`, never each other.
"""
