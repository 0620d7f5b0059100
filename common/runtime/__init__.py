"""How a command runs: torch's thread count, derived seeds, mixed precision, huge pages, processes under
torchrun, memory estimates, output checks and locks, checkpoint files, canonical JSON records, file hashes,
and every environment switch the project reads (:mod:`common.runtime.environment`)."""
