"""`python -m reeflift`: the command line (reeflift/cli.py)."""
from reeflift.cli import main

raise SystemExit(main())
