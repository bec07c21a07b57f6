import sys
from pathlib import Path

# Tests import the repository's packages and tests.helpers without installation tricks.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
