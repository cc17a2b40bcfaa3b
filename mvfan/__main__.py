"""`python -m mvfan` runs the command line."""

from mvfan.cli import main

raise SystemExit(main())
