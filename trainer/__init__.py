"""CasMVSNet trained semi-supervised (SDA-MVS objective); depth prediction, fusion and evaluation."""

from common.huge_pages import prefer_huge_pages

prefer_huge_pages()  # before torch is imported: see common.huge_pages
