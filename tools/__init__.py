"""Tools run by hand from the repository root (``python -m tools.<name>``): the kill-and-resume stress run, the
finetuning ladder's mutation tests and the stage fingerprints of a code move; results in ``tools/results/``."""
