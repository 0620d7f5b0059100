"""Data formats and datasets: the MVS files (cam.txt, pair.txt, PFM, PLY, images) and their headers, the
on-disk layouts, the open-time scene checks, the torch dataset and its sample unit ids, label splits, the
style-shard format, and colmap2mvsnet's depth ranges and view selection."""
