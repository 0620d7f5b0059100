"""``python -m common.sources.synth``: the generator's command line (:mod:`common.sources.synth.cli`)."""

from common.sources.synth.cli import app

app()
