"""`python -m mamps COMMAND ...`: the `mamps` command."""

from mamps.cli import main

main()
