"""``python -m app.cli``: the ``handover`` command."""

from app.cli.main import main

main()
