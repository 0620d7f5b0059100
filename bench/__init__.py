"""Speed benchmarks: scripts run as `python -m bench.<name>` (Makefile targets), never timed tests."""

from common.runtime.huge_pages import prefer_huge_pages

prefer_huge_pages()  # before torch is imported: see common.runtime.huge_pages
