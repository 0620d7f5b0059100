"""The pipeline's stage chains, declared once (`make all`, `make all LABELED=synthetic`, `make ablation`,
`make alpha-sweep`: ``python -m pipeline``), each stage a `stylegen` / `trainer` / `common.sources` subprocess
recorded in a skip-when-complete ledger. Modules: :mod:`pipeline.ledger` (the steps and their ledger),
:mod:`pipeline.chain` (each stage's command line and the chains), :mod:`pipeline.__main__` (the CLI).
`make evidence` (:mod:`evidence`) builds its steps from the same command lines. Imports :mod:`common` only.
"""
