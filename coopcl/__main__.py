"""``python -m coopcl``: the ``coopcl`` command."""
from coopcl._command import main

if __name__ == "__main__":
    main()
