import sys

from companion.cli import main

if __name__ == "__main__":  # spawned worker processes (train-verifier --workers) import this module too
    sys.exit(main())
