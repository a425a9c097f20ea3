"""``python -m formsim``: the ``formsim`` command (:func:`formsim.cli.main`)."""

from .cli import main

main()
