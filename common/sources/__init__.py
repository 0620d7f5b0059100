"""Where datasets come from: the synthetic DTU-like generator (:mod:`common.sources.synth`), the converters of
GTA-SfM and of scikit-image's Middlebury pair into the generic layout, and the input size that fits a
dataset's photos (the zero-label chain's synthetic source is generated at it)."""
