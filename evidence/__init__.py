"""`make evidence`: the paper's UDA and SSL tables (and the label-percentage sweep) over several seeds.

The package only runs the `stylegen`, `trainer` and `common.sources.synth` command lines as subprocesses (those
:class:`pipeline.chain.Commands` declares, in :mod:`pipeline.ledger`'s skip-when-complete steps) and reads their
outputs with :mod:`common`; it never imports stylegen or trainer. Modules: :mod:`evidence.protocol` (datasets,
rows, scale), :mod:`evidence.runs` (the prepared artefacts and one run's fit/predict/fuse/evaluate chain),
:mod:`evidence.tables` (mean +- std, paired differences, results.md), :mod:`evidence.plots` (PNG figures),
:mod:`evidence.__main__` (the CLI).
The generated result pages: :mod:`evidence.results_page` (docs/results/evidence.md), :mod:`evidence.demo_page`
(docs/results/demo.md, written by `make all`) and :mod:`evidence.provenance` (the machine, commit, date and
command of a page's figures; bench's speed and paper-check pages use it too).
"""
