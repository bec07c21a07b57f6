import sys

from .formation_cli import main

sys.exit(main())
