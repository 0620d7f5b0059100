"""CasMVSNet trained semi-supervised (SDA-MVS objective); depth prediction, fusion and evaluation.

Importing it (or any of its modules) changes nothing in the process: a command sets what it needs at its
start (:func:`trainer.cli.start`)."""
