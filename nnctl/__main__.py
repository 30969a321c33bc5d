"""``python -m nnctl``: the same as the ``nnctl`` console script."""
import sys

from nnctl.main import main

sys.exit(main())
