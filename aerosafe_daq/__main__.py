"""``python -m aerosafe_daq`` is the ``aerosafe`` command."""

from .cli import main

main()
