"""The offline augmentation stage: WCT style translation (STM) + spatial propagation (GPM) -> HDF5 shards."""

from common.runtime.huge_pages import prefer_huge_pages

prefer_huge_pages()  # before torch is imported: see common.runtime.huge_pages
