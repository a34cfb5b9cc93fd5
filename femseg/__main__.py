"""``python -m femseg``: run the command-line interface."""

from femseg.cli import main

raise SystemExit(main())
