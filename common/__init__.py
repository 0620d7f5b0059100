"""Shared by both stages, in three sub-packages by concern, plus what every one of them uses.

- :mod:`common.data`: the data formats and the datasets (files, layouts, open-time checks, samples, label
  splits, the style-shard format, view selection).
- :mod:`common.runtime`: how a command runs (threads, seeds, precision, huge pages, processes, memory,
  outputs and locks, checkpoints, environment switches, file hashes).
- :mod:`common.sources`: where datasets come from (the synthetic generator, the GTA-SfM and Middlebury
  converters, the size that fits a dataset's photos).
- Top level: :mod:`common.errors` (the two error types), :mod:`common.geometry` (multi-view geometry in
  torch), and the settings: :mod:`common.options` (command-line values), :mod:`common.cli_options` (the
  options both CLIs share) and :mod:`common.profiles` (one TOML file per dataset setting).

Nothing in here knows about training; `stylegen` and `trainer` import `common`, never each other. ``sources``
builds on ``data`` and ``runtime``; neither of those imports ``sources``.
"""
