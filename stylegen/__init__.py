"""The offline augmentation stage: WCT style translation (STM) + spatial propagation (GPM) -> HDF5 shards."""
