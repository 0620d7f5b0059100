"""``python -m common.synth``: the generator's command line (:mod:`common.synth.cli`)."""

from common.synth.cli import app

app()
